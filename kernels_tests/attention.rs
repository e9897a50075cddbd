//! attention with a key-padding mask. Tolerance 1e-5 relative to the softmax-weighted |v|:
//! f32 dot products over dh <= 64 terms and a softmax over <= 40 keys.

use crate::common::*;
use rand::{rngs::StdRng, Rng};
use unshuffle::ops::attention::{reference, Dims};
use unshuffle::Device;

const TOL: f64 = 1e-5;

/// Random masks with ragged real-token counts; scene 0 fully masked, scene 1 a single real
/// token (when there are at least 2 scenes).
fn masks(rng: &mut StdRng, batch: usize, n: usize) -> Vec<u32> {
    let mut m = vec![0u32; batch * n];
    for b in 0..batch {
        let real = match b {
            0 if batch > 1 => 0,
            1 => 1,
            _ => rng.random_range(1..=n),
        };
        // Real tokens at random places, not only a prefix.
        let mut places: Vec<usize> = (0..n).collect();
        for i in (1..n).rev() {
            places.swap(i, rng.random_range(0..=i));
        }
        for &j in &places[..real] {
            m[b * n + j] = 1;
        }
    }
    m
}

/// `chains`: with `Some(c)`, a random bias `[batch / c, heads, n, n]` of scale 2 shared by
/// each c scenes.
fn check_biased(dev: &Device, name: &str, dims: Dims, chains: Option<usize>) {
    let Dims {
        batch,
        tokens: n,
        d,
        heads,
    } = dims;
    let (mut rng, seed) = rng(&format!("attention {name} {dims:?} {chains:?}"));
    let qkv = normal(&mut rng, batch * n * 3 * d, 1.0);
    let mask = masks(&mut rng, batch, n);
    let bias = chains.map(|c| (c, normal(&mut rng, batch / c * heads * n * n, 2.0)));
    let biased = bias
        .as_ref()
        .map(|(c, b)| dev.upload(b, &[batch / c, heads, n, n]).unwrap());
    let out = dev
        .attention(
            &dev.upload(&qkv, &[batch, n, 3 * d]).unwrap(),
            &dev.upload(&mask, &[batch, n]).unwrap(),
            heads,
            biased.as_ref(),
        )
        .unwrap();
    let got = dev.to_vec(&out).unwrap();
    // The reference takes a block per scene.
    let per_scene: Option<Vec<f32>> = bias.as_ref().map(|(c, b)| {
        let per = heads * n * n;
        (0..batch)
            .flat_map(|s| b[s / c * per..][..per].to_vec())
            .collect()
    });
    let per_scene = per_scene.as_deref();
    let want = reference(&qkv, &mask, dims, per_scene);
    // The weighted sum of v can cancel: scale by the same weights applied to |v|.
    let abs_v: Vec<f32> = qkv
        .iter()
        .enumerate()
        .map(|(i, &v)| if i % (3 * d) >= 2 * d { v.abs() } else { v })
        .collect();
    let scale = reference(&abs_v, &mask, dims, per_scene);
    assert_close_scaled(
        &format!("attention {name} {dims:?}"),
        seed,
        &got,
        &want,
        &scale,
        TOL,
    );
    for (i, &v) in got.iter().enumerate() {
        if mask[i / d] == 0 {
            assert_eq!(v, 0.0, "padded query row {} not zero (seed {seed})", i / d);
        }
    }
}

const CASES: &[(usize, usize, usize, usize)] = &[
    (1, 1, 4, 1),
    (3, 5, 8, 2),
    (4, 16, 128, 4),
    (2, 33, 96, 3),
    (5, 40, 64, 8),
    (2, 7, 160, 1), // dh = 160: more than one 64-wide block
];

fn check(dev: &Device, name: &str, dims: Dims) {
    check_biased(dev, name, dims, None)
}

fn all_cases(dev: &Device, name: &str) {
    for &(batch, tokens, d, heads) in CASES {
        let dims = Dims {
            batch,
            tokens,
            d,
            heads,
        };
        check(dev, name, dims);
        // A bias per scene, and one shared by each of the chains of an episode.
        check_biased(dev, name, dims, Some(1));
        if batch % 2 == 0 {
            check_biased(dev, name, dims, Some(2));
        }
    }
}

#[test]
fn attention_cpu_matches_reference() {
    all_cases(&cpu(), "cpu");
}

#[test]
fn attention_fallback_matches_reference() {
    if let Some(dev) = fallback() {
        all_cases(&dev, "fallback");
    }
}

#[test]
fn attention_fallback_chunked_over_scenes() {
    let Some(dev) = fresh_fallback() else { return };
    dev.gpu().unwrap().set_max_binding(8192);
    let dims = Dims {
        batch: 9,
        tokens: 12,
        d: 16,
        heads: 2,
    };
    check(&dev, "chunked", dims);
    // Each chunk's scenes find their episode's bias past the chunk's start.
    check_biased(&dev, "chunked", dims, Some(1));
    check_biased(&dev, "chunked", dims, Some(3));
}

#[test]
fn padded_tokens_never_change_real_outputs() {
    let (mut rng, seed) = rng("attention padding");
    let (batch, n, d, heads) = (3, 10, 32, 4);
    let mut qkv = normal(&mut rng, batch * n * 3 * d, 1.0);
    let mask = masks(&mut rng, batch, n);
    let mut devices = vec![cpu()];
    devices.extend(fallback());
    for dev in devices {
        let run = |qkv: &[f32]| {
            let out = dev
                .attention(
                    &dev.upload(qkv, &[batch, n, 3 * d]).unwrap(),
                    &dev.upload(&mask, &[batch, n]).unwrap(),
                    heads,
                    None,
                )
                .unwrap();
            dev.to_vec(&out).unwrap()
        };
        let before = run(&qkv);
        for (i, v) in qkv.iter_mut().enumerate() {
            if mask[i / (3 * d)] == 0 {
                *v = 1e3 * (i as f32).sin();
            }
        }
        assert_eq!(before, run(&qkv), "{} (seed {seed})", dev.backend_name());
    }
}
