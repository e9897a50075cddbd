//! The Philox stream of shaders/random.wgsl equals the native one bit for bit.

use crate::common::*;
use rand::Rng;
use unshuffle::bridge::random::{key_of, stream};

#[test]
fn philox_stream_is_bit_identical_on_cpu_and_fallback() {
    let Some(gpu) = fallback() else { return };
    let (mut rng, seed) = rng("philox stream");
    let key = key_of(rng.random());
    let c = [rng.random(), rng.random(), 0];
    let len = 1000 + rng.random_range(0..100);
    let cpu = cpu();
    let want = cpu.to_vec(&stream(&cpu, len, c, key).unwrap()).unwrap();
    let got = gpu.to_vec(&stream(&gpu, len, c, key).unwrap()).unwrap();
    assert_eq!(got.len(), want.len());
    if let Some(i) = (0..want.len()).find(|&i| got[i] != want[i]) {
        panic!(
            "word {i} differs (seed {seed}): fallback {:#x}, cpu {:#x}",
            got[i], want[i]
        );
    }
}
