//! The f32 maths of the native kernels: e^x, erfc and exact-erf GELU with its derivative,
//! without libm, as scalar functions and on vector registers. The vector forms repeat the
//! scalar ones operation for operation, so every lane gives the scalar function's bits (a NaN
//! input gives NaN in both, its payload aside).
//!
//! The AVX2 forms take N registers at once: the polynomials are long dependency chains, and
//! independent ones side by side give the out-of-order core work while each waits.

#[cfg(target_arch = "x86_64")]
use std::arch::x86_64::*;

/// The Cody-Waite split of ln 2 used by [`exp_f32`] (the high part has few bits, so n * LN2_HI
/// is exact), and its rounding constant.
const LN2_HI: f32 = 0.693_359_4;
const LN2_LO: f32 = -2.121_944_4e-4;
const ROUND: f32 = 12_582_912.0;
/// 1/sqrt(2 pi), the normal density's factor.
const INV_SQRT_2PI: f32 = 0.398_942_3;
/// e^r's Taylor coefficients after the leading 1/720, innermost first (Horner's scheme).
const EXP_POLY: [f32; 6] = [1.0 / 120.0, 1.0 / 24.0, 1.0 / 6.0, 0.5, 1.0, 1.0];
/// Numerical Recipes' erfc fit after its leading 0.170_872_77, innermost first.
const ERFC_POLY: [f32; 9] = [
    -0.822_152_23,
    1.488_515_9,
    -1.135_204,
    0.278_868_07,
    -0.186_288_06,
    0.096_784_18,
    0.374_091_96,
    1.000_023_7,
    -1.265_512_2,
];

/// e^x in f32 without libm's expf, so loops over it vectorise where the CPU has FMA (without
/// it, `mul_add` is a software fmaf: exact and deterministic, slow). Cody-Waite reduction x = n ln2 + r with
/// |r| <= ln2/2, e^r by its degree-6 Taylor polynomial (truncation r^7/7! < 5e-8 relative) in
/// fused multiply-adds, and 2^n from exponent bits. Results below e^-87 flush to zero.
///
/// The polynomials here and in [`erfc_f32`] step by fused multiply-adds: a vector unit then
/// needs one instruction of 4 cycles' latency a step instead of two of 3 each, which made
/// GELU in the GEMM epilogue twice as fast (the vector forms below, bit for bit).
#[inline(always)]
pub(crate) fn exp_f32(x: f32) -> f32 {
    // Adding 1.5 * 2^23 rounds to the nearest integer n and leaves n in the low mantissa bits:
    // no float-to-int conversion, so the loop vectorises on every x86 level.
    let xc = x.clamp(-87.0, 88.0);
    let shifted = xc * std::f32::consts::LOG2_E + ROUND;
    let n = shifted - ROUND;
    let n_int = shifted.to_bits().wrapping_sub(ROUND.to_bits());
    let r = (xc - n * LN2_HI) - n * LN2_LO;
    let p = EXP_POLY
        .iter()
        .fold(1.0 / 720.0, |p: f32, &c| r.mul_add(p, c));
    let scale = f32::from_bits(n_int.wrapping_add(127) << 23);
    if x < -87.0 {
        0.0
    } else {
        p * scale
    }
}

/// erfc(x) in f32 by Numerical Recipes' Chebyshev fit (fractional error < 1.2e-7), the same
/// formula as `shaders/gelu.wgsl`. Branch-free, so loops over it vectorise.
#[inline(always)]
fn erfc_f32(x: f32) -> f32 {
    let z = x.abs();
    let t = 1.0 / (1.0 + 0.5 * z);
    let poly = ERFC_POLY
        .iter()
        .fold(0.170_872_77, |p: f32, &c| t.mul_add(p, c));
    let r = t * exp_f32(-z * z + poly);
    if x < 0.0 {
        2.0 - r
    } else {
        r
    }
}

/// Exact-erf GELU in f32 (the native backend's): x/2 erfc(-x/sqrt 2).
#[inline(always)]
pub fn gelu_f32(x: f32) -> f32 {
    0.5 * x * erfc_f32(-std::f32::consts::FRAC_1_SQRT_2 * x)
}

/// d gelu / dx = Phi(x) + x phi(x), with Phi(x) = erfc(-x/sqrt 2)/2.
#[inline(always)]
pub fn gelu_grad_f32(x: f32) -> f32 {
    0.5 * erfc_f32(-std::f32::consts::FRAC_1_SQRT_2 * x) + x * INV_SQRT_2PI * exp_f32(-0.5 * x * x)
}

/// `exp_f32` on N registers of 8 lanes.
#[cfg(target_arch = "x86_64")]
#[target_feature(enable = "avx2,fma")]
pub(crate) fn exp8<const N: usize>(x: [__m256; N]) -> [__m256; N] {
    let s = _mm256_set1_ps;
    let mut out = x;
    let (mut xc, mut n, mut r, mut p) = ([s(0.0); N], [s(0.0); N], [s(0.0); N], [s(0.0); N]);
    let mut n_int = [_mm256_setzero_si256(); N];
    for i in 0..N {
        // NaN is the second operand, so min/max pass it on as the scalar clamp does.
        xc[i] = _mm256_min_ps(s(88.0), _mm256_max_ps(s(-87.0), x[i]));
        let shifted = _mm256_add_ps(_mm256_mul_ps(xc[i], s(std::f32::consts::LOG2_E)), s(ROUND));
        n[i] = _mm256_sub_ps(shifted, s(ROUND));
        n_int[i] = _mm256_sub_epi32(
            _mm256_castps_si256(shifted),
            _mm256_set1_epi32(ROUND.to_bits() as i32),
        );
    }
    for i in 0..N {
        r[i] = _mm256_sub_ps(
            _mm256_sub_ps(xc[i], _mm256_mul_ps(n[i], s(LN2_HI))),
            _mm256_mul_ps(n[i], s(LN2_LO)),
        );
        p[i] = s(1.0 / 720.0);
    }
    for c in EXP_POLY {
        for i in 0..N {
            p[i] = _mm256_fmadd_ps(r[i], p[i], s(c));
        }
    }
    for i in 0..N {
        let scale = _mm256_castsi256_ps(_mm256_slli_epi32::<23>(_mm256_add_epi32(
            n_int[i],
            _mm256_set1_epi32(127),
        )));
        let below = _mm256_cmp_ps::<_CMP_LT_OQ>(x[i], s(-87.0));
        out[i] = _mm256_blendv_ps(_mm256_mul_ps(p[i], scale), s(0.0), below);
    }
    out
}

/// `erfc_f32` on N registers.
#[cfg(target_arch = "x86_64")]
#[target_feature(enable = "avx2,fma")]
fn erfc8<const N: usize>(x: [__m256; N]) -> [__m256; N] {
    let s = _mm256_set1_ps;
    let abs = _mm256_castsi256_ps(_mm256_set1_epi32(i32::MAX));
    let (mut za, mut t, mut poly, mut arg) = ([s(0.0); N], [s(0.0); N], [s(0.0); N], [s(0.0); N]);
    for i in 0..N {
        za[i] = _mm256_and_ps(x[i], abs);
        t[i] = _mm256_div_ps(s(1.0), _mm256_add_ps(s(1.0), _mm256_mul_ps(s(0.5), za[i])));
        poly[i] = s(0.170_872_77);
    }
    for c in ERFC_POLY {
        for i in 0..N {
            poly[i] = _mm256_fmadd_ps(t[i], poly[i], s(c));
        }
    }
    for i in 0..N {
        let neg_za = _mm256_xor_ps(za[i], s(-0.0));
        arg[i] = _mm256_add_ps(_mm256_mul_ps(neg_za, za[i]), poly[i]);
    }
    let e = exp8(arg);
    let mut out = x;
    for i in 0..N {
        let r = _mm256_mul_ps(t[i], e[i]);
        let negative = _mm256_cmp_ps::<_CMP_LT_OQ>(x[i], s(0.0));
        out[i] = _mm256_blendv_ps(r, _mm256_sub_ps(s(2.0), r), negative);
    }
    out
}

/// `gelu_f32` on N registers.
#[cfg(target_arch = "x86_64")]
#[target_feature(enable = "avx2,fma")]
pub(crate) fn gelu8<const N: usize>(x: [__m256; N]) -> [__m256; N] {
    let s = _mm256_set1_ps;
    let mut z = x;
    for i in 0..N {
        z[i] = _mm256_mul_ps(s(-std::f32::consts::FRAC_1_SQRT_2), x[i]);
    }
    let e = erfc8(z);
    let mut out = x;
    for i in 0..N {
        out[i] = _mm256_mul_ps(_mm256_mul_ps(s(0.5), x[i]), e[i]);
    }
    out
}

/// `gelu_grad_f32` on N registers: Phi(x) + x phi(x).
#[cfg(target_arch = "x86_64")]
#[target_feature(enable = "avx2,fma")]
pub(crate) fn gelu_grad8<const N: usize>(x: [__m256; N]) -> [__m256; N] {
    let s = _mm256_set1_ps;
    let (mut z, mut q) = (x, x);
    for i in 0..N {
        z[i] = _mm256_mul_ps(s(-std::f32::consts::FRAC_1_SQRT_2), x[i]);
        q[i] = _mm256_mul_ps(_mm256_mul_ps(s(-0.5), x[i]), x[i]);
    }
    let (e, g) = (erfc8(z), exp8(q));
    let mut out = x;
    for i in 0..N {
        let density = _mm256_mul_ps(_mm256_mul_ps(x[i], s(INV_SQRT_2PI)), g[i]);
        out[i] = _mm256_add_ps(_mm256_mul_ps(s(0.5), e[i]), density);
    }
    out
}

/// `v = f(v)` over a slice, f one of the maps above: 4 registers at a time, the tail through
/// a zero-padded block.
#[cfg(target_arch = "x86_64")]
#[target_feature(enable = "avx2,fma")]
pub(crate) fn map8_in_place(v: &mut [f32], f: impl Fn([__m256; 4]) -> [__m256; 4]) {
    blocks8(v, None, |x, _| f(x));
}

/// `dy *= gelu'(z)` over two slices of one length (the backward of GELU).
#[cfg(target_arch = "x86_64")]
#[target_feature(enable = "avx2,fma")]
pub(crate) fn gelu_backward8(dy: &mut [f32], z: &[f32]) {
    blocks8(dy, Some(z), |g, z| {
        let d = gelu_grad8(z);
        [0, 1, 2, 3].map(|i| _mm256_mul_ps(g[i], d[i]))
    });
}

/// `v = f(v, w)` in blocks of 32 lanes (w = v where there is no second operand).
#[cfg(target_arch = "x86_64")]
#[target_feature(enable = "avx2,fma")]
fn blocks8(v: &mut [f32], w: Option<&[f32]>, f: impl Fn([__m256; 4], [__m256; 4]) -> [__m256; 4]) {
    if let Some(w) = w {
        assert_eq!(v.len(), w.len(), "operand lengths");
    }
    let load = |b: &[f32]| {
        let b = &b[..32];
        // SAFETY: `b` holds 32 f32, read as four 8-lane vectors.
        [0, 1, 2, 3].map(|i| unsafe { _mm256_loadu_ps(b.as_ptr().add(8 * i)) })
    };
    let block = |b: &mut [f32], c: Option<&[f32]>| {
        let x = load(b);
        let y = f(x, c.map_or(x, load));
        for (i, yi) in y.iter().enumerate() {
            // SAFETY: as in `load`.
            unsafe { _mm256_storeu_ps(b[8 * i..][..8].as_mut_ptr(), *yi) };
        }
    };
    let whole = v.len() - v.len() % 32;
    let (body, tail) = v.split_at_mut(whole);
    for (i, b) in body.chunks_exact_mut(32).enumerate() {
        block(b, w.map(|w| &w[32 * i..]));
    }
    if !tail.is_empty() {
        let (mut pad, mut pad_w) = ([0.0f32; 32], [0.0f32; 32]);
        pad[..tail.len()].copy_from_slice(tail);
        if let Some(w) = w {
            pad_w[..tail.len()].copy_from_slice(&w[whole..]);
        }
        block(&mut pad, w.map(|_| &pad_w[..]));
        let len = tail.len();
        tail.copy_from_slice(&pad[..len]);
    }
}

/// [`gelu_f32`] on 16 lanes, operation for operation.
#[cfg(target_arch = "x86_64")]
#[target_feature(enable = "avx512f")]
pub(crate) fn gelu16(x: __m512) -> __m512 {
    let s = _mm512_set1_ps;
    let erfc = erfc16(_mm512_mul_ps(s(-std::f32::consts::FRAC_1_SQRT_2), x));
    _mm512_mul_ps(_mm512_mul_ps(s(0.5), x), erfc)
}

/// [`gelu_grad_f32`] on 16 lanes: Phi(x) + x phi(x).
#[cfg(target_arch = "x86_64")]
#[target_feature(enable = "avx512f")]
fn gelu_grad16(x: __m512) -> __m512 {
    let s = _mm512_set1_ps;
    let e = erfc16(_mm512_mul_ps(s(-std::f32::consts::FRAC_1_SQRT_2), x));
    let g = exp16(_mm512_mul_ps(_mm512_mul_ps(s(-0.5), x), x));
    let density = _mm512_mul_ps(_mm512_mul_ps(x, s(INV_SQRT_2PI)), g);
    _mm512_add_ps(_mm512_mul_ps(s(0.5), e), density)
}

/// `erfc_f32` on 16 lanes.
#[cfg(target_arch = "x86_64")]
#[target_feature(enable = "avx512f")]
fn erfc16(z: __m512) -> __m512 {
    let s = _mm512_set1_ps;
    let za = _mm512_abs_ps(z);
    let t = _mm512_div_ps(s(1.0), _mm512_add_ps(s(1.0), _mm512_mul_ps(s(0.5), za)));
    let mut poly = s(0.170_872_77);
    for c in ERFC_POLY {
        poly = _mm512_fmadd_ps(t, poly, s(c));
    }
    let arg = _mm512_add_ps(_mm512_mul_ps(_mm512_sub_ps(s(0.0), za), za), poly);
    let r = _mm512_mul_ps(t, exp16(arg));
    let negative = _mm512_cmp_ps_mask::<_CMP_LT_OQ>(z, s(0.0));
    _mm512_mask_blend_ps(negative, r, _mm512_sub_ps(s(2.0), r))
}

/// GELU over a slice in place, 16 lanes at a time (the tail under a mask).
#[cfg(target_arch = "x86_64")]
#[target_feature(enable = "avx512f")]
pub(crate) fn gelu_in_place16(v: &mut [f32]) {
    blocks16(v, None, |x, _| gelu16(x));
}

/// `dy *= gelu'(z)` over two slices of one length, 16 lanes at a time.
#[cfg(target_arch = "x86_64")]
#[target_feature(enable = "avx512f")]
pub(crate) fn gelu_backward16(dy: &mut [f32], z: &[f32]) {
    blocks16(dy, Some(z), |g, z| _mm512_mul_ps(g, gelu_grad16(z)));
}

/// `v = f(v, w)` 16 lanes at a time (w = v where there is no second operand).
#[cfg(target_arch = "x86_64")]
#[target_feature(enable = "avx512f")]
fn blocks16(v: &mut [f32], w: Option<&[f32]>, f: impl Fn(__m512, __m512) -> __m512) {
    if let Some(w) = w {
        assert_eq!(v.len(), w.len(), "operand lengths");
    }
    for start in (0..v.len()).step_by(16) {
        let mask = ((1u32 << (v.len() - start).min(16)) - 1) as __mmask16;
        // SAFETY: the mask keeps the lanes from `start` to the end of both slices (at most
        // 16); masked-off lanes are neither read nor written.
        unsafe {
            let x = _mm512_maskz_loadu_ps(mask, v.as_ptr().add(start));
            let y = w.map_or(x, |w| _mm512_maskz_loadu_ps(mask, w.as_ptr().add(start)));
            _mm512_mask_storeu_ps(v.as_mut_ptr().add(start), mask, f(x, y));
        }
    }
}

/// `exp_f32` on 16 lanes, operation for operation.
#[cfg(target_arch = "x86_64")]
#[target_feature(enable = "avx512f")]
fn exp16(x: __m512) -> __m512 {
    let s = _mm512_set1_ps;
    let xc = _mm512_min_ps(s(88.0), _mm512_max_ps(s(-87.0), x));
    let shifted = _mm512_add_ps(_mm512_mul_ps(xc, s(std::f32::consts::LOG2_E)), s(ROUND));
    let n = _mm512_sub_ps(shifted, s(ROUND));
    let n_int = _mm512_sub_epi32(
        _mm512_castps_si512(shifted),
        _mm512_set1_epi32(ROUND.to_bits() as i32),
    );
    let r = _mm512_sub_ps(
        _mm512_sub_ps(xc, _mm512_mul_ps(n, s(LN2_HI))),
        _mm512_mul_ps(n, s(LN2_LO)),
    );
    let mut p = s(1.0 / 720.0);
    for c in EXP_POLY {
        p = _mm512_fmadd_ps(r, p, s(c));
    }
    let scale = _mm512_castsi512_ps(_mm512_slli_epi32::<23>(_mm512_add_epi32(
        n_int,
        _mm512_set1_epi32(127),
    )));
    let below = _mm512_cmp_ps_mask::<_CMP_LT_OQ>(x, s(-87.0));
    _mm512_mask_blend_ps(below, _mm512_mul_ps(p, scale), s(0.0))
}

#[cfg(all(test, target_arch = "x86_64"))]
mod tests {
    use super::*;
    use crate::ops::isa::Isa;

    /// Values of every magnitude the maps meet, both signs, zeros and the clamp's edges.
    fn inputs() -> Vec<f32> {
        let mut xs: Vec<f32> = (0..1 << 16)
            .map(|i: u32| {
                let h = i.wrapping_mul(2_654_435_761) % 20_011;
                (h as f32 / 20_011.0 - 0.5) * if h.is_multiple_of(7) { 40.0 } else { 8.0 }
            })
            .collect();
        xs.extend([
            0.0,
            -0.0,
            1e-30,
            -1e-30,
            8.0,
            -8.0,
            12.0,
            -12.0,
            87.0,
            -87.0,
            88.5,
            -87.5,
            90.0,
            -90.0,
            1e30,
            -1e30,
            1e-40,
            -1e-40,
            f32::INFINITY,
            f32::NEG_INFINITY,
            f32::NAN,
        ]);
        // The E-step's range of e^x, (-87, 0]: a component far from a point.
        xs.extend((0..4096).map(|i| -87.0 * i as f32 / 4096.0));
        xs
    }

    /// The same bits, or both NaN (payloads may differ).
    fn same(got: f32, want: f32) -> bool {
        got.to_bits() == want.to_bits() || (got.is_nan() && want.is_nan())
    }

    fn check8(name: &str, f: fn([__m256; 4]) -> [__m256; 4], scalar: fn(f32) -> f32) {
        let xs = inputs();
        let mut ys = xs.clone();
        // SAFETY: AVX2 and FMA were detected by the caller.
        unsafe { map8_in_place(&mut ys, f) };
        for (&x, &y) in xs.iter().zip(&ys) {
            assert!(
                same(y, scalar(x)),
                "{name}({x:e}): {y:e} against {:e}",
                scalar(x)
            );
        }
    }

    #[test]
    fn the_avx2_maps_are_the_scalar_ones_bit_for_bit() {
        if !Isa::Avx2.runs_here() {
            return;
        }
        check8("exp", |x| unsafe { exp8(x) }, exp_f32);
        check8("gelu", |x| unsafe { gelu8(x) }, gelu_f32);
        check8("gelu'", |x| unsafe { gelu_grad8(x) }, gelu_grad_f32);
        let z = inputs();
        let dy: Vec<f32> = z.iter().rev().copied().collect();
        let mut got = dy.clone();
        // SAFETY: AVX2 and FMA were detected.
        unsafe { gelu_backward8(&mut got, &z) };
        for ((&g, &d), &x) in got.iter().zip(&dy).zip(&z) {
            assert!(same(g, d * gelu_grad_f32(x)), "backward at {x:e}");
        }
    }

    #[test]
    fn the_avx512_maps_are_the_scalar_ones_bit_for_bit() {
        if !Isa::Avx512.runs_here() {
            return;
        }
        // Lengths of whole registers, with a masked tail, and inside one register; the
        // buffers go on past the slice with sentinels the masked stores must leave alone.
        let all = inputs();
        for len in [all.len(), 37, 32, 17, 16, 5, 1, 0] {
            let z = &all[..len];
            let dy: Vec<f32> = z.iter().rev().copied().collect();
            let sentinel = |v: &[f32]| [v, &[7.0; 16]].concat();
            let (mut gelu, mut backward) = (sentinel(z), sentinel(&dy));
            // SAFETY: AVX-512F was detected.
            unsafe {
                gelu_in_place16(&mut gelu[..len]);
                gelu_backward16(&mut backward[..len], z);
            }
            for ((&x, &d), (&g, &b)) in z.iter().zip(&dy).zip(gelu.iter().zip(&backward)) {
                assert!(same(g, gelu_f32(x)), "gelu({x:e}): {g:e}");
                assert!(same(b, d * gelu_grad_f32(x)), "backward at {x:e}: {b:e}");
            }
            assert!(gelu[len..]
                .iter()
                .chain(&backward[len..])
                .all(|&v| v == 7.0));
        }
    }
}
