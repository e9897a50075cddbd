//! The f32 EM loops on AVX2 registers: a block of 8 points a register, each lane the same
//! operations in the same order as `generic`'s (multiplies and adds apart, e^x by
//! `ops::math::exp8`, the scalar exp's twin), so the bits are the generic loops'.

use super::{check_blocks, lane_sum, Density, Points, BLOCK, LOWEST};
use crate::ops::isa::Isa;
use crate::ops::math::exp8;
use std::arch::x86_64::*;

pub fn runs_here() -> bool {
    Isa::Avx2.runs_here()
}

/// The 8 lanes of a register.
#[inline(always)]
fn lanes(v: __m256) -> [f32; BLOCK] {
    // SAFETY: __m256 and [f32; 8] have one size, and every bit pattern is an f32.
    unsafe { std::mem::transmute(v) }
}

/// The block at point b of an axis.
#[inline(always)]
fn load(v: &[f32], b: usize) -> __m256 {
    let v = &v[b..b + BLOCK];
    // SAFETY: `v` holds 8 f32.
    unsafe { _mm256_loadu_ps(v.as_ptr()) }
}

#[inline(always)]
fn store(v: &mut [f32], b: usize, x: __m256) {
    let v = &mut v[b..b + BLOCK];
    // SAFETY: `v` holds 8 f32.
    unsafe { _mm256_storeu_ps(v.as_mut_ptr(), x) }
}

/// A density's constants, broadcast.
struct Wide {
    mean: [__m256; 3],
    prec: [__m256; 6],
    log_norm: __m256,
}

#[target_feature(enable = "avx2,fma")]
pub fn e_chunk(x: Points<f32>, live: &[(usize, Density<f32>)], rows: &mut [f32]) -> f32 {
    check_blocks(&x, x.axes[0].len());
    let s = _mm256_set1_ps;
    let len = x.axes[0].len();
    let wide: Vec<Wide> = live
        .iter()
        .map(|(_, d)| Wide {
            mean: d.mean.map(|v| s(v)),
            prec: d.prec.map(|v| s(v)),
            log_norm: s(d.log_norm),
        })
        .collect();
    let mut e = vec![_mm256_setzero_ps(); live.len()];
    let mut total = [0.0f32; BLOCK];
    for b in (0..len).step_by(BLOCK) {
        let xs = x.axes.map(|a| load(a, b));
        let mut best = s(LOWEST as f32);
        for (l, w) in e.iter_mut().zip(&wide) {
            let d = [0, 1, 2].map(|a| _mm256_sub_ps(xs[a], w.mean[a]));
            let q = &w.prec;
            let y0 = _mm256_mul_ps(q[0], d[0]);
            let y1 = _mm256_add_ps(_mm256_mul_ps(q[1], d[0]), _mm256_mul_ps(q[2], d[1]));
            let y2 = _mm256_add_ps(
                _mm256_add_ps(_mm256_mul_ps(q[3], d[0]), _mm256_mul_ps(q[4], d[1])),
                _mm256_mul_ps(q[5], d[2]),
            );
            let squares = _mm256_add_ps(
                _mm256_add_ps(_mm256_mul_ps(y0, y0), _mm256_mul_ps(y1, y1)),
                _mm256_mul_ps(y2, y2),
            );
            *l = _mm256_sub_ps(w.log_norm, _mm256_mul_ps(s(0.5), squares));
            // best > l ? best : l, as `max(best, l)`.
            best = _mm256_max_ps(best, *l);
        }
        let mut sum = _mm256_setzero_ps();
        for l in e.iter_mut() {
            [*l] = exp8([_mm256_sub_ps(*l, best)]);
            sum = _mm256_add_ps(sum, *l);
        }
        // The logarithms by libm, lane by lane, as the generic loop takes them.
        let (best, sum) = (lanes(best), lanes(sum));
        let mut inv = [0.0f32; BLOCK];
        for p in 0..x.valid.saturating_sub(b).min(BLOCK) {
            total[p] += best[p] + sum[p].ln();
            inv[p] = 1.0 / sum[p];
        }
        // SAFETY: `inv` holds 8 f32.
        let inv = unsafe { _mm256_loadu_ps(inv.as_ptr()) };
        for (l, &(j, _)) in e.iter().zip(live) {
            store(rows, j * len + b, _mm256_mul_ps(*l, inv));
        }
    }
    lane_sum(total)
}

#[target_feature(enable = "avx2,fma")]
pub fn mass_sums(x: Points<f32>, r: &[f32]) -> [f32; 4] {
    check_blocks(&x, r.len());
    let mut acc = [_mm256_setzero_ps(); 4];
    for b in (0..r.len()).step_by(BLOCK) {
        let rb = load(r, b);
        acc[0] = _mm256_add_ps(acc[0], rb);
        for a in 0..3 {
            acc[a + 1] = _mm256_add_ps(acc[a + 1], _mm256_mul_ps(rb, load(x.axes[a], b)));
        }
    }
    acc.map(|v| lane_sum(lanes(v)))
}

#[target_feature(enable = "avx2,fma")]
pub fn scatter_sums(x: Points<f32>, r: &[f32], m: [f32; 3]) -> [f32; 6] {
    check_blocks(&x, r.len());
    let m = m.map(|v| _mm256_set1_ps(v));
    let mut acc = [_mm256_setzero_ps(); 6];
    for b in (0..r.len()).step_by(BLOCK) {
        let rb = load(r, b);
        let d = [0, 1, 2].map(|a| _mm256_sub_ps(load(x.axes[a], b), m[a]));
        let terms = [
            _mm256_mul_ps(d[0], d[0]),
            _mm256_mul_ps(d[1], d[0]),
            _mm256_mul_ps(d[1], d[1]),
            _mm256_mul_ps(d[2], d[0]),
            _mm256_mul_ps(d[2], d[1]),
            _mm256_mul_ps(d[2], d[2]),
        ];
        for (s, t) in terms.into_iter().enumerate() {
            acc[s] = _mm256_add_ps(acc[s], _mm256_mul_ps(rb, t));
        }
    }
    acc.map(|v| lane_sum(lanes(v)))
}
