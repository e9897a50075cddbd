//! linear: x W^T + b (+ GELU).
//!
//! Tolerance 1e-5 relative to |x| |W|^T + |b| (whole output, L2): f32 accumulation over k <= 600 terms loses about
//! sqrt(k) * 6e-8 = 1.5e-6 in the worst rows; GELU adds its 1.2e-7 erfc fit.

use crate::common::*;
use rand::Rng;
use unshuffle::ops::gemm::{self, Isa, PackedWeight};
use unshuffle::ops::linear::{reference, Fused};
use unshuffle::ops::norm;
use unshuffle::{Activation, Device};

const TOL: f64 = 1e-5;

/// m, n, k: single elements, tile multiples (64) and sizes that are not.
const SHAPES: &[[usize; 3]] = &[
    [1, 1, 1],
    [1, 7, 3],
    [64, 64, 16],
    [67, 45, 33],
    [130, 193, 17],
    [16, 384, 128],
    [33, 128, 512],
    [200, 70, 129],
    // k past the native GEMM's 256-wide chunks: partial sums wait in y between chunks.
    [29, 40, 600],
    [13, 33, 1031],
];

fn check(dev: &Device, name: &str, [m, n, k]: [usize; 3], bias: bool, act: Activation) {
    let (mut rng, seed) = rng(&format!("linear {name} {m}x{n}x{k} bias={bias} {act:?}"));
    let x = normal(&mut rng, m * k, 1.0);
    let w = normal(&mut rng, n * k, 1.0 / (k as f32).sqrt());
    let b = normal(&mut rng, n, 0.5);
    let xt = dev.upload(&x, &[m, k]).unwrap();
    let wt = dev.upload(&w, &[n, k]).unwrap();
    let bt = dev.upload(&b, &[n]).unwrap();
    let y = dev.linear(&xt, &wt, bias.then_some(&bt), act).unwrap();
    assert_eq!(y.shape(), [m, n]);
    let got = dev.to_vec(&y).unwrap();
    let want = reference(&x, &w, bias.then_some(&b[..]), [m, n, k], act);
    // GELU's slope is at most 1.13, so the linear part's magnitudes scale its error too.
    let abs = |v: &[f32]| v.iter().map(|a| a.abs()).collect::<Vec<f32>>();
    let (ax, aw, ab) = (abs(&x), abs(&w), abs(&b));
    let scale = reference(
        &ax,
        &aw,
        bias.then_some(&ab[..]),
        [m, n, k],
        Activation::None,
    );
    assert_close_scaled(
        &format!("linear {name} {m}x{n}x{k}"),
        seed,
        &got,
        &want,
        &scale,
        TOL,
    );
}

fn all_cases(dev: &Device, name: &str) {
    // The cases' bias and activation flags replay with UNSHUFFLE_TEST_SEED like their inputs.
    let (mut flip, _) = rng(&format!("linear {name} flags"));
    for &shape in SHAPES {
        let act = if flip.random() {
            Activation::Gelu
        } else {
            Activation::None
        };
        check(dev, name, shape, flip.random(), act);
    }
    check(dev, name, [37, 29, 61], true, Activation::Gelu);
    check(dev, name, [37, 29, 61], false, Activation::None);
}

#[test]
fn linear_cpu_matches_reference() {
    all_cases(&cpu(), "cpu");
}

#[test]
fn linear_fallback_matches_reference() {
    if let Some(dev) = fallback() {
        all_cases(&dev, "fallback");
    }
}

#[test]
fn linear_fallback_chunked_under_a_small_binding_limit() {
    let Some(dev) = fresh_fallback() else { return };
    // 4 KiB bindings: 200 rows of 129 floats need many chunks at aligned offsets.
    dev.gpu().unwrap().set_max_binding(4096);
    check(&dev, "chunked", [200, 24, 32], true, Activation::Gelu);
    check(&dev, "chunked", [131, 8, 64], false, Activation::None);
}

/// `act(LayerNorm(x) W^T + b) + r`, the fused form the encoder layers use: the reference is
/// the f64 LayerNorm of x, then the f64 linear layer on its rounded rows, then + r. Tolerance
/// as above, the LayerNorm's own f32 error (about 1e-6 of its unit-scale rows) included.
fn check_fused(dev: &Device, name: &str, [m, n, k]: [usize; 3], act: Activation) {
    let (mut rng, seed) = rng(&format!("linear fused {name} {m}x{n}x{k} {act:?}"));
    let x: Vec<f32> = normal(&mut rng, m * k, 2.0)
        .iter()
        .map(|v| v + 3.0)
        .collect();
    let gamma = normal(&mut rng, k, 1.0);
    let beta = normal(&mut rng, k, 0.5);
    let w = normal(&mut rng, n * k, 1.0 / (k as f32).sqrt());
    let b = normal(&mut rng, n, 0.5);
    let r = normal(&mut rng, m * n, 1.0);
    let up = |v: &[f32], shape: &[usize]| dev.upload(v, shape).unwrap();
    let (gt, bt) = (up(&gamma, &[k]), up(&beta, &[k]));
    let rt = up(&r, &[m, n]);
    let fused = Fused {
        norm: Some((&gt, &bt, 1e-5)),
        residual: Some(&rt),
    };
    let y = dev
        .linear_fused(
            &up(&x, &[m, k]),
            &up(&w, &[n, k]),
            Some(&up(&b, &[n])),
            act,
            fused,
        )
        .unwrap();
    let got = dev.to_vec(&y).unwrap();
    let normed: Vec<f32> = norm::reference(&x, &gamma, &beta, k, 1e-5)
        .iter()
        .map(|&v| v as f32)
        .collect();
    let lin = reference(&normed, &w, Some(&b), [m, n, k], act);
    let want: Vec<f64> = lin.iter().zip(&r).map(|(&l, &r)| l + r as f64).collect();
    let abs = |v: &[f32]| v.iter().map(|a| a.abs()).collect::<Vec<f32>>();
    let scale: Vec<f64> = reference(
        &abs(&normed),
        &abs(&w),
        Some(&abs(&b)),
        [m, n, k],
        Activation::None,
    )
    .iter()
    .zip(&r)
    .map(|(&s, &r)| s + r.abs() as f64)
    .collect();
    assert_close_scaled(
        &format!("linear fused {name} {m}x{n}x{k}"),
        seed,
        &got,
        &want,
        &scale,
        TOL,
    );
}

#[test]
fn linear_fused_with_norm_and_residual_matches_reference() {
    let devices: Vec<(&str, Device)> = std::iter::once(("cpu", cpu()))
        .chain(fallback().map(|d| ("fallback", d)))
        .collect();
    for (name, dev) in &devices {
        for (i, &shape) in [[1, 1, 3], [67, 45, 33], [16, 384, 128], [29, 40, 600]]
            .iter()
            .enumerate()
        {
            let act = if i % 2 == 0 {
                Activation::Gelu
            } else {
                Activation::None
            };
            check_fused(dev, name, shape, act);
        }
    }
}

#[test]
fn linear_fused_rejects_mismatched_norm_and_residual() {
    let dev = cpu();
    let x = dev.upload(&[0.0; 6], &[2, 3]).unwrap();
    let w = dev.upload(&[0.0; 12], &[4, 3]).unwrap();
    let g = dev.upload(&[1.0; 4], &[4]).unwrap();
    let fused = Fused {
        norm: Some((&g, &g, 1e-5)),
        residual: None,
    };
    let err = dev
        .linear_fused(&x, &w, None, Activation::None, fused)
        .unwrap_err();
    assert!(err.to_string().contains("should be [3]"), "{err}");
    let r = dev.upload(&[0.0; 6], &[2, 3]).unwrap();
    let fused = Fused {
        norm: None,
        residual: Some(&r),
    };
    let err = dev
        .linear_fused(&x, &w, None, Activation::None, fused)
        .unwrap_err();
    assert!(err.to_string().contains("residual [2, 3]"), "{err}");
}

/// The native backend keeps a weight's packing with its storage; a reshaped view of the same
/// storage is another weight and must not reuse it, and a GPU weight is an error, not a panic.
#[test]
fn linear_cpu_packs_a_reshaped_weight_afresh() {
    let dev = cpu();
    let w: Vec<f32> = (0..12).map(|i| i as f32 * 0.25 - 1.0).collect();
    let wt = dev.upload(&w, &[4, 3]).unwrap();
    let x = dev.upload(&[1.0, 2.0, 3.0], &[1, 3]).unwrap();
    let y = dev
        .to_vec(&dev.linear(&x, &wt, None, Activation::None).unwrap())
        .unwrap();
    let want = reference(&[1.0, 2.0, 3.0], &w, None, [1, 4, 3], Activation::None);
    assert_close("linear [4, 3]", 0, &y, &want, TOL);
    let x2: Vec<f32> = (0..6).map(|i| i as f32).collect();
    let w2 = wt.reshape(&[2, 6]).unwrap();
    let y2 = dev.linear(
        &dev.upload(&x2, &[1, 6]).unwrap(),
        &w2,
        None,
        Activation::None,
    );
    let want2 = reference(&x2, &w, None, [1, 2, 6], Activation::None);
    assert_close(
        "linear [2, 6] view",
        0,
        &dev.to_vec(&y2.unwrap()).unwrap(),
        &want2,
        TOL,
    );
    if let Some(gpu) = fallback() {
        let on_gpu = gpu.upload(&w, &[4, 3]).unwrap();
        let err = dev.linear(&x, &on_gpu, None, Activation::None).unwrap_err();
        assert!(err.to_string().contains("gpu"), "{err}");
    }
}

#[test]
fn linear_cpu_is_independent_of_thread_count() {
    let (mut rng, _) = rng("linear threads");
    let (m, n, k) = (150, 90, 70);
    let x = normal(&mut rng, m * k, 1.0);
    let w = normal(&mut rng, n * k, 1.0);
    let run = |threads| {
        let pool = rayon::ThreadPoolBuilder::new()
            .num_threads(threads)
            .build()
            .unwrap();
        pool.install(|| {
            let dev = cpu();
            let y = dev
                .linear(
                    &dev.upload(&x, &[m, k]).unwrap(),
                    &dev.upload(&w, &[n, k]).unwrap(),
                    None,
                    Activation::Gelu,
                )
                .unwrap();
            dev.to_vec(&y).unwrap()
        })
    };
    let one = run(1);
    assert!(
        one == run(2) && one == run(3),
        "results depend on the thread count"
    );
}

#[test]
fn linear_rejects_mismatched_shapes() {
    let dev = cpu();
    let x = dev.upload(&[0.0; 6], &[2, 3]).unwrap();
    let w = dev.upload(&[0.0; 8], &[2, 4]).unwrap();
    let err = dev.linear(&x, &w, None, Activation::None).unwrap_err();
    assert!(err.to_string().contains("expected [n, 3]"), "{err}");
}

/// A random pre-norm feed-forward block: x `[m, d]`, norm, W1 `[h, d]`, b1, W2 `[d, h]`, b2.
struct Block {
    x: Vec<f32>,
    gamma: Vec<f32>,
    beta: Vec<f32>,
    w1: Vec<f32>,
    b1: Vec<f32>,
    w2: Vec<f32>,
    b2: Vec<f32>,
}

fn random_block(rng: &mut rand::rngs::StdRng, [m, d, h]: [usize; 3]) -> Block {
    Block {
        x: normal(rng, m * d, 1.5).iter().map(|v| v + 1.0).collect(),
        gamma: normal(rng, d, 1.0),
        beta: normal(rng, d, 0.5),
        w1: normal(rng, h * d, 1.0 / (d as f32).sqrt()),
        b1: normal(rng, h, 0.5),
        w2: normal(rng, d * h, 1.0 / (h as f32).sqrt()),
        b2: normal(rng, d, 0.5),
    }
}

/// `Device::feed_forward` on `dev`, or as two fused linear layers.
fn run_block(dev: &Device, b: &Block, [m, d, h]: [usize; 3], two_layers: bool) -> Vec<f32> {
    let up = |v: &[f32], shape: &[usize]| dev.upload(v, shape).unwrap();
    let x = up(&b.x, &[m, d]);
    let (gamma, beta) = (up(&b.gamma, &[d]), up(&b.beta, &[d]));
    let (w1, b1, w2, b2) = (
        up(&b.w1, &[h, d]),
        up(&b.b1, &[h]),
        up(&b.w2, &[d, h]),
        up(&b.b2, &[d]),
    );
    let y = if two_layers {
        let normed = Fused {
            norm: Some((&gamma, &beta, 1e-5)),
            residual: None,
        };
        let f = dev
            .linear_fused(&x, &w1, Some(&b1), Activation::Gelu, normed)
            .unwrap();
        let plus = Fused {
            norm: None,
            residual: Some(&x),
        };
        dev.linear_fused(&f, &w2, Some(&b2), Activation::None, plus)
            .unwrap()
    } else {
        dev.feed_forward(&x, (&gamma, &beta, 1e-5), (&w1, &b1), (&w2, &b2))
            .unwrap()
    };
    dev.to_vec(&y).unwrap()
}

/// The native backend's row tasks give the bits of the two layers run one after the other,
/// with every vector instruction set this CPU runs (they give the bits of one chain): rows
/// that end inside a task and inside a microkernel block, hidden widths that are not whole
/// panels, either product past the 256-wide k chunks, on 1 to 3 threads. The output is
/// poisoned (NaN) before each run.
#[test]
fn feed_forward_row_tasks_give_the_two_layers_bits() {
    let cases = [
        ([1, 8, 32], 1),
        ([97, 33, 50], 2),
        ([250, 16, 300], 3),
        ([100, 300, 40], 2),
    ];
    let isas: Vec<Isa> = [Isa::Avx512, Isa::Avx2]
        .into_iter()
        .filter(|isa| isa.runs_here())
        .collect();
    for (shape @ [m, d, h], threads) in cases {
        let (mut rng, seed) = rng(&format!("feed forward {shape:?}"));
        let b = random_block(&mut rng, shape);
        let two = run_block(&cpu(), &b, shape, true);
        let pool = rayon::ThreadPoolBuilder::new()
            .num_threads(threads)
            .build()
            .unwrap();
        for &isa in &isas {
            let mut y = vec![f32::NAN; m * d];
            pool.install(|| {
                gemm::feed_forward(
                    &b.x,
                    m,
                    (&b.gamma, &b.beta, 1e-5),
                    (&PackedWeight::new(&b.w1, h, d, isa), &b.b1),
                    (&PackedWeight::new(&b.w2, d, h, isa), &b.b2),
                    &mut y,
                )
            });
            let same = y.iter().zip(&two).all(|(a, b)| a.to_bits() == b.to_bits());
            assert!(
                same,
                "feed forward {shape:?} {isa:?} differs from the two layers (seed {seed})"
            );
        }
    }
}

/// Against the f64 composition (tolerance as the fused linear's, over both products): on the
/// fallback adapter (two linear layers) and on the native backend with rows enough for its
/// row tasks on two threads (17 tasks).
#[test]
fn feed_forward_matches_reference() {
    assert!(
        1600usize.div_ceil(gemm::FF_ROWS) >= gemm::FF_TASKS_PER_THREAD * 2,
        "the cpu case reaches the row tasks"
    );
    let mut devices = vec![("cpu", cpu(), [1600, 24, 96])];
    devices.extend(fallback().map(|d| ("fallback", d, [37, 24, 96])));
    let pool = rayon::ThreadPoolBuilder::new()
        .num_threads(2)
        .build()
        .unwrap();
    for (name, dev, shape @ [m, d, h]) in devices {
        let (mut rng, seed) = rng(&format!("feed forward reference {name}"));
        let b = random_block(&mut rng, shape);
        let got = pool.install(|| run_block(&dev, &b, shape, false));
        let f32s = |v: Vec<f64>| v.iter().map(|&v| v as f32).collect::<Vec<f32>>();
        let normed = f32s(norm::reference(&b.x, &b.gamma, &b.beta, d, 1e-5));
        let hidden = f32s(reference(
            &normed,
            &b.w1,
            Some(&b.b1),
            [m, h, d],
            Activation::Gelu,
        ));
        let out = reference(&hidden, &b.w2, Some(&b.b2), [m, d, h], Activation::None);
        let want: Vec<f64> = out.iter().zip(&b.x).map(|(&o, &x)| o + x as f64).collect();
        let abs = |v: &[f32]| v.iter().map(|a| a.abs()).collect::<Vec<f32>>();
        let scale: Vec<f64> = reference(
            &abs(&hidden),
            &abs(&b.w2),
            Some(&abs(&b.b2)),
            [m, d, h],
            Activation::None,
        )
        .iter()
        .zip(&b.x)
        .map(|(&s, &x)| s + x.abs() as f64)
        .collect();
        assert_close_scaled(
            &format!("feed forward {name}"),
            seed,
            &got,
            &want,
            &scale,
            TOL,
        );
    }
}

#[test]
fn feed_forward_rejects_mismatched_weights() {
    let dev = cpu();
    let up = |shape: &[usize]| {
        dev.upload(&vec![0.5; shape.iter().product()], shape)
            .unwrap()
    };
    let (x, g, w1, b1, b2) = (up(&[5, 8]), up(&[8]), up(&[32, 8]), up(&[32]), up(&[8]));
    for w2 in [up(&[8, 31]), up(&[32, 8])] {
        let err = dev
            .feed_forward(&x, (&g, &g, 1e-5), (&w1, &b1), (&w2, &b2))
            .unwrap_err()
            .to_string();
        assert!(
            err.contains("feed_forward") && err.contains("second weight"),
            "{err}"
        );
    }
}
