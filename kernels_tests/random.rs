//! The generator of shaders/philox.wgsl against the native one: Philox words bit for bit,
//! normals within 1e-6.

use crate::common::*;
use rand::Rng;
use unshuffle::rng::{key_of, streams};

#[test]
fn philox_words_identical_and_normals_within_1e_6_on_cpu_and_fallback() {
    let Some(gpu) = fallback() else { return };
    let (mut rng, seed) = rng("philox streams");
    let key = key_of(rng.random());
    let c = [rng.random(), rng.random(), 0];
    let len = 1000 + rng.random_range(0..100);
    let cpu = cpu();
    let (cpu_words, cpu_normals) = streams(&cpu, len, c, key).unwrap();
    let (gpu_words, gpu_normals) = streams(&gpu, len, c, key).unwrap();
    let (want, got) = (
        cpu.to_vec(&cpu_words).unwrap(),
        gpu.to_vec(&gpu_words).unwrap(),
    );
    assert_eq!(got.len(), want.len());
    if let Some(i) = (0..want.len()).find(|&i| got[i] != want[i]) {
        panic!(
            "word {i} differs (seed {seed}): fallback {:#x}, cpu {:#x}",
            got[i], want[i]
        );
    }
    // Normals: same words, same polynomial ln and cos; only f32 rounding (and a compiler's fused
    // multiply-adds) may differ. Bound 1e-6 absolute, as SPEC section 7 asks.
    let (want, got) = (
        cpu.to_vec(&cpu_normals).unwrap(),
        gpu.to_vec(&gpu_normals).unwrap(),
    );
    assert!(
        got.iter().all(|v| v.is_finite()),
        "unwritten normal (seed {seed})"
    );
    let worst = want
        .iter()
        .zip(&got)
        .map(|(a, b)| (a - b).abs())
        .fold(0.0f32, f32::max);
    assert!(worst < 1e-6, "normals differ by {worst:e} (seed {seed})");
}
