//! The host's own limits, measured: the f32 FMA rate of a register-only loop on every core, and
//! the memory bandwidth of a parallel copy. Kernel benchmarks are reported as shares of these.

use rayon::prelude::*;
use std::time::Instant;

/// Independent accumulators per thread: enough to cover the FMA latency (4-5 cycles) times the
/// two FMA pipes, so the loop runs at the issue rate.
const ACCUMULATORS: usize = 12;

/// The loop's FLOPs: an FMA counts 2.
fn fma_loop_flops(lanes: usize, iters: u64) -> f64 {
    2.0 * (ACCUMULATORS * lanes) as f64 * iters as f64
}

/// The portable loop (no vector unit assumed).
fn fma_loop_scalar(iters: u64, seed: f32) -> f32 {
    const LANES: usize = 8;
    let mut acc = [[seed; LANES]; ACCUMULATORS];
    let (a, b) = (0.999_999f32, 1e-7f32);
    for _ in 0..iters {
        for row in acc.iter_mut() {
            for v in row.iter_mut() {
                *v = *v * a + b;
            }
        }
    }
    acc.iter().flatten().sum()
}

// The vector loops use intrinsics: the measurement must not depend on what the auto-vectoriser
// makes of a loop.
#[cfg(target_arch = "x86_64")]
#[target_feature(enable = "avx2,fma")]
fn fma_loop_avx2(iters: u64, seed: f32) -> f32 {
    use std::arch::x86_64::*;
    let (a, b) = (_mm256_set1_ps(0.999_999), _mm256_set1_ps(1e-7));
    let mut acc = [_mm256_set1_ps(seed); ACCUMULATORS];
    for _ in 0..iters {
        for v in acc.iter_mut() {
            *v = _mm256_fmadd_ps(*v, a, b);
        }
    }
    let mut out = [0.0f32; 8];
    let sum = acc
        .iter()
        .fold(_mm256_setzero_ps(), |s, &v| _mm256_add_ps(s, v));
    // SAFETY: `out` holds 8 f32.
    unsafe { _mm256_storeu_ps(out.as_mut_ptr(), sum) };
    out.iter().sum()
}

#[cfg(target_arch = "x86_64")]
#[target_feature(enable = "avx512f")]
fn fma_loop_avx512(iters: u64, seed: f32) -> f32 {
    use std::arch::x86_64::*;
    let (a, b) = (_mm512_set1_ps(0.999_999), _mm512_set1_ps(1e-7));
    let mut acc = [_mm512_set1_ps(seed); ACCUMULATORS];
    for _ in 0..iters {
        for v in acc.iter_mut() {
            *v = _mm512_fmadd_ps(*v, a, b);
        }
    }
    let sum = acc
        .iter()
        .fold(_mm512_setzero_ps(), |s, &v| _mm512_add_ps(s, v));
    _mm512_reduce_add_ps(sum)
}

/// The widest FMA loop this CPU runs: (name, lanes, loop).
type FmaLoop = (&'static str, usize, fn(u64, f32) -> f32);

fn widest_fma_loop() -> FmaLoop {
    #[cfg(target_arch = "x86_64")]
    {
        // SAFETY (both): each loop runs only where its features were detected.
        if std::arch::is_x86_feature_detected!("avx512f") {
            return ("avx512", 16, |i, s| unsafe { fma_loop_avx512(i, s) });
        }
        if is_x86_feature_detected!("avx2") && is_x86_feature_detected!("fma") {
            return ("avx2", 8, |i, s| unsafe { fma_loop_avx2(i, s) });
        }
    }
    ("scalar", 8, fma_loop_scalar)
}

/// The instruction set the peak is measured with (the widest available).
pub fn peak_isa() -> &'static str {
    widest_fma_loop().0
}

/// Peak f32 rate of all threads, in GFLOP/s (an FMA counts 2), over about `seconds`.
pub fn peak_gflops(seconds: f64) -> f64 {
    let threads = rayon::current_num_threads();
    let (_, lanes, fma_loop) = widest_fma_loop();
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
        let flops = fma_loop_flops(lanes, iters) * threads as f64;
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

/// The CPU's model name (from /proc/cpuinfo where there is one), its vector extensions as
/// detected at run time, and the threads in use: what a benchmark figure is recorded with.
pub fn host_description() -> String {
    let name = std::fs::read_to_string("/proc/cpuinfo")
        .ok()
        .and_then(|info| {
            info.lines()
                .find(|l| l.starts_with("model name"))
                .and_then(|l| l.split(':').nth(1))
                .map(|n| n.trim().to_string())
        })
        .unwrap_or_else(|| std::env::consts::ARCH.to_string());
    let mut features: Vec<&str> = Vec::new();
    #[cfg(target_arch = "x86_64")]
    {
        for (have, name) in [
            (is_x86_feature_detected!("avx2"), "avx2"),
            (is_x86_feature_detected!("fma"), "fma"),
            (is_x86_feature_detected!("avx512f"), "avx512f"),
            (is_x86_feature_detected!("avx512bf16"), "avx512bf16"),
        ] {
            if have {
                features.push(name);
            }
        }
    }
    format!(
        "{name} ({}; {} threads)",
        if features.is_empty() {
            "no vector extensions detected".to_string()
        } else {
            features.join(", ")
        },
        rayon::current_num_threads()
    )
}
