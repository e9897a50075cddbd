//! The host's own limits, measured: the f32 FMA rate of a register-only loop on every core, and
//! the memory bandwidth of a parallel copy. Kernel benchmarks are reported as shares of these.

use rayon::prelude::*;
use std::time::Instant;

/// Independent accumulators per thread: enough to cover the FMA latency (4-5 cycles) times the
/// two FMA pipes, so the loop runs at the issue rate.
const ACCUMULATORS: usize = 12;
const LANES: usize = 8;

#[inline(always)]
fn fma_loop_body<const FMA: bool>(iters: u64, seed: f32) -> f32 {
    let mut acc = [[seed; LANES]; ACCUMULATORS];
    let (a, b) = (0.999_999f32, 1e-7f32);
    for _ in 0..iters {
        for row in acc.iter_mut() {
            for v in row.iter_mut() {
                *v = if FMA { v.mul_add(a, b) } else { *v * a + b };
            }
        }
    }
    acc.iter().flatten().sum()
}

#[cfg(target_arch = "x86_64")]
#[target_feature(enable = "avx2,fma")]
fn fma_loop_avx2(iters: u64, seed: f32) -> f32 {
    fma_loop_body::<true>(iters, seed)
}

fn fma_loop(iters: u64, seed: f32) -> f32 {
    #[cfg(target_arch = "x86_64")]
    if is_x86_feature_detected!("avx2") && is_x86_feature_detected!("fma") {
        // SAFETY: the features were detected on this CPU.
        return unsafe { fma_loop_avx2(iters, seed) };
    }
    fma_loop_body::<false>(iters, seed)
}

/// Peak f32 rate of all threads, in GFLOP/s (an FMA counts 2), over about `seconds`.
pub fn peak_gflops(seconds: f64) -> f64 {
    let threads = rayon::current_num_threads();
    // Calibrate the iteration count on one thread, then run every thread at once.
    let mut iters = 1u64 << 16;
    loop {
        let t = Instant::now();
        std::hint::black_box(fma_loop(iters, 1.0));
        if t.elapsed().as_secs_f64() > 0.05 {
            break;
        }
        iters *= 2;
    }
    let mut best = 0.0f64;
    let rounds = ((seconds / 0.1).ceil() as usize).max(3);
    for _ in 0..rounds {
        let t = Instant::now();
        let sum: f32 = (0..threads)
            .into_par_iter()
            .map(|i| fma_loop(iters, 1.0 + i as f32))
            .sum();
        std::hint::black_box(sum);
        let flops = 2.0 * (ACCUMULATORS * LANES) as f64 * iters as f64 * threads as f64;
        best = best.max(flops / t.elapsed().as_secs_f64() / 1e9);
    }
    best
}

/// Memory bandwidth of a parallel copy of 256 MiB, in GB/s counting bytes read plus written.
pub fn copy_bandwidth_gbs() -> f64 {
    let n = 64 << 20;
    let src = vec![1.0f32; n];
    let mut dst = vec![0.0f32; n];
    let mut best = 0.0f64;
    for _ in 0..5 {
        let t = Instant::now();
        dst.par_chunks_mut(1 << 16)
            .zip(src.par_chunks(1 << 16))
            .for_each(|(d, s)| d.copy_from_slice(s));
        std::hint::black_box(&dst);
        best = best.max(2.0 * 4.0 * n as f64 / t.elapsed().as_secs_f64() / 1e9);
    }
    best
}
