//! linear: x W^T + b (+ GELU).
//!
//! Tolerance 1e-5 relative to |x| |W|^T + |b| (whole output, L2): f32 accumulation over k <= 600 terms loses about
//! sqrt(k) * 6e-8 = 1.5e-6 in the worst rows; GELU adds its 1.2e-7 erfc fit.

use crate::common::*;
use rand::Rng;
use unshuffle::ops::linear::reference;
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
