//! The GEMM's microkernels: one MR x NR block of y over a chunk of k, then its epilogue. Each
//! element is one fused multiply-add per k in ascending order (a multiply and an add on CPUs
//! without FMA), so the instruction sets agree bit for bit.

use crate::ops::math::gelu_f32;
#[cfg(target_arch = "x86_64")]
use crate::ops::math::{gelu16, gelu8};

/// One block's place in y and its epilogue operands, already offset to the block.
pub(super) struct Tile {
    pub(super) rows: usize,
    pub(super) cols: usize,
    /// Row stride of y and of the residual.
    pub(super) ld: usize,
    pub(super) out: *mut f32,
    pub(super) bias: Option<*const f32>,
    pub(super) residual: Option<*const f32>,
    pub(super) gelu: bool,
    /// The first chunk of k starts from zero, later ones from the partial sums in y.
    pub(super) first: bool,
    /// The last chunk applies the epilogue; earlier ones store the partial sums.
    pub(super) last: bool,
}

/// The portable microkernel (CPUs without FMA: a multiply, then an add). The accumulators are
/// a local array so they stay in registers.
#[inline(always)]
pub(super) unsafe fn kernel_body<const MR: usize, const NR: usize>(
    a: &[f32],
    panel: &[f32],
    k: usize,
    t: &Tile,
) {
    let (a, panel) = (&a[..k * MR], &panel[..k * NR]);
    let mut acc = [[0.0f32; NR]; MR];
    if !t.first {
        for (i, row) in acc.iter_mut().enumerate().take(t.rows) {
            // SAFETY: row i of the block lies inside y (see `gemm`).
            let y = unsafe { std::slice::from_raw_parts(t.out.add(i * t.ld), t.cols) };
            row[..t.cols].copy_from_slice(y);
        }
    }
    for (av, wv) in a.chunks_exact(MR).zip(panel.chunks_exact(NR)) {
        for (i, &av) in av.iter().enumerate() {
            for j in 0..NR {
                acc[i][j] += av * wv[j];
            }
        }
    }
    for (i, row) in acc.iter_mut().enumerate().take(t.rows) {
        let row = &mut row[..t.cols];
        if !t.last {
            // SAFETY: as below.
            unsafe { std::ptr::copy_nonoverlapping(row.as_ptr(), t.out.add(i * t.ld), t.cols) };
            continue;
        }
        if let Some(b) = t.bias {
            // SAFETY: the bias holds `cols` values from the block's first column.
            let b = unsafe { std::slice::from_raw_parts(b, t.cols) };
            row.iter_mut().zip(b).for_each(|(v, &b)| *v += b);
        }
        if t.gelu {
            row.iter_mut().for_each(|v| *v = gelu_f32(*v));
        }
        if let Some(r) = t.residual {
            // SAFETY: the residual has y's layout; row i of the block lies inside it.
            let r = unsafe { std::slice::from_raw_parts(r.add(i * t.ld), t.cols) };
            row.iter_mut().zip(r).for_each(|(v, &r)| *v += r);
        }
        // SAFETY: row i of the block lies inside y (see `gemm`).
        unsafe { std::ptr::copy_nonoverlapping(row.as_ptr(), t.out.add(i * t.ld), t.cols) };
    }
}

/// The AVX2 build with intrinsics: 6 rows x 2 ymm accumulators, each k one broadcast per row
/// and two fused multiply-adds, per element the operations of the AVX-512 kernel; full blocks
/// load and store whole vectors, the edge blocks through lane masks. The epilogue runs GELU
/// on two rows (4 registers) at a time, so its polynomial chains overlap.
#[cfg(target_arch = "x86_64")]
#[target_feature(enable = "avx2,fma")]
pub(super) unsafe fn kernel_avx2(a: &[f32], panel: &[f32], k: usize, t: &Tile) {
    use std::arch::x86_64::*;
    const MR: usize = 6;
    let (a, panel) = (&a[..k * MR], &panel[..k * 16]);
    let full = t.cols == 16;
    let lane = _mm256_setr_epi32(0, 1, 2, 3, 4, 5, 6, 7);
    let masks = [0, 8].map(|from| {
        let n = t.cols.saturating_sub(from).min(8) as i32;
        _mm256_cmpgt_epi32(_mm256_set1_epi32(n), lane)
    });
    // SAFETY (every load and store below): a full block's rows hold 16 elements from the
    // block's first column in y, the residual and the bias; an edge block's masks keep only
    // the lanes inside them, and masked-off lanes are never accessed (their addresses are
    // formed with wrapping arithmetic).
    let load = |p: *const f32, h: usize| unsafe {
        if full {
            _mm256_loadu_ps(p)
        } else {
            _mm256_maskload_ps(p, masks[h])
        }
    };
    let store = |p: *mut f32, h: usize, v: __m256| unsafe {
        if full {
            _mm256_storeu_ps(p, v)
        } else {
            _mm256_maskstore_ps(p, masks[h], v)
        }
    };
    let at = |i: usize, h: usize| i * t.ld + 8 * h;
    let mut c = [[_mm256_setzero_ps(); 2]; MR];
    if !t.first {
        for (i, ci) in c.iter_mut().enumerate().take(t.rows) {
            for (h, v) in ci.iter_mut().enumerate() {
                *v = load(t.out.wrapping_add(at(i, h)), h);
            }
        }
    }
    // One k of the block: two panel vectors, a broadcast and two FMAs per row.
    let step = |c: &mut [[__m256; 2]; MR], av: &[f32], wv: &[f32]| {
        // SAFETY: `wv` holds 16 f32, read as two unaligned 8-lane vectors.
        let (w0, w1) = unsafe {
            (
                _mm256_loadu_ps(wv.as_ptr()),
                _mm256_loadu_ps(wv.as_ptr().add(8)),
            )
        };
        for i in 0..MR {
            let x = _mm256_set1_ps(av[i]);
            c[i][0] = _mm256_fmadd_ps(x, w0, c[i][0]);
            c[i][1] = _mm256_fmadd_ps(x, w1, c[i][1]);
        }
    };
    // Two k a turn, so the loop's bookkeeping and register moves are paid half as often.
    let (a2, p2) = (a.chunks_exact(2 * MR), panel.chunks_exact(2 * 16));
    let (a_tail, p_tail) = (a2.remainder(), p2.remainder());
    for (av, wv) in a2.zip(p2) {
        step(&mut c, &av[..MR], &wv[..16]);
        step(&mut c, &av[MR..], &wv[16..]);
    }
    if !a_tail.is_empty() {
        step(&mut c, a_tail, p_tail);
    }
    if t.last {
        if let Some(b) = t.bias {
            let b = [load(b, 0), load(b.wrapping_add(8), 1)];
            for ci in &mut c {
                ci[0] = _mm256_add_ps(ci[0], b[0]);
                ci[1] = _mm256_add_ps(ci[1], b[1]);
            }
        }
        if t.gelu {
            for pair in c.chunks_exact_mut(2) {
                let g = gelu8([pair[0][0], pair[0][1], pair[1][0], pair[1][1]]);
                pair[0] = [g[0], g[1]];
                pair[1] = [g[2], g[3]];
            }
        }
        if let Some(r) = t.residual {
            for (i, ci) in c.iter_mut().enumerate().take(t.rows) {
                for (h, v) in ci.iter_mut().enumerate() {
                    *v = _mm256_add_ps(*v, load(r.wrapping_add(at(i, h)), h));
                }
            }
        }
    }
    for (i, ci) in c.iter().enumerate().take(t.rows) {
        for (h, &v) in ci.iter().enumerate() {
            store(t.out.wrapping_add(at(i, h)), h, v);
        }
    }
}

/// The AVX-512 build with intrinsics: LLVM prefers 256-bit vectors on these CPUs and would not
/// use the zmm registers from the generic body. Same operations per element as the others.
#[cfg(target_arch = "x86_64")]
#[target_feature(enable = "avx512f")]
pub(super) unsafe fn kernel_avx512(a: &[f32], panel: &[f32], k: usize, t: &Tile) {
    use std::arch::x86_64::*;
    const MR: usize = 12;
    let (a, panel) = (&a[..k * MR], &panel[..k * 32]);
    let lanes = |from: usize| -> __mmask16 {
        let n = t.cols.saturating_sub(from).min(16);
        ((1u32 << n) - 1) as __mmask16
    };
    let masks = [lanes(0), lanes(16)];
    // Row by row over all MR (a loop bounded by `t.rows` would keep the accumulators in a
    // stack array that is zeroed with memset on every call).
    let mut c: [[__m512; 2]; MR] = std::array::from_fn(|i| {
        std::array::from_fn(|h| {
            if t.first || i >= t.rows {
                _mm512_setzero_ps()
            } else {
                // SAFETY: the kept lanes lie inside y (see below).
                unsafe { _mm512_maskz_loadu_ps(masks[h], t.out.wrapping_add(i * t.ld + 16 * h)) }
            }
        })
    });
    for (av, wv) in a.chunks_exact(MR).zip(panel.chunks_exact(32)) {
        // SAFETY: `wv` holds 32 f32, read as two unaligned 16-lane vectors.
        let (w0, w1) = unsafe {
            (
                _mm512_loadu_ps(wv.as_ptr()),
                _mm512_loadu_ps(wv.as_ptr().add(16)),
            )
        };
        for i in 0..MR {
            let x = _mm512_set1_ps(av[i]);
            c[i][0] = _mm512_fmadd_ps(x, w0, c[i][0]);
            c[i][1] = _mm512_fmadd_ps(x, w1, c[i][1]);
        }
    }
    // SAFETY (the loads and stores below): the lanes the masks keep stay inside the bias, the
    // residual and y, whose rows hold `cols` elements from the block's first column; masked-off
    // lanes are never accessed (the pointers to them are formed with wrapping arithmetic).
    let bias = t.bias.map(|b| unsafe {
        [
            _mm512_maskz_loadu_ps(masks[0], b),
            _mm512_maskz_loadu_ps(masks[1], b.wrapping_add(16)),
        ]
    });
    for (i, ci) in c.iter().enumerate().take(t.rows) {
        for h in 0..2 {
            let mut v = ci[h];
            if !t.last {
                unsafe {
                    _mm512_mask_storeu_ps(t.out.wrapping_add(i * t.ld + 16 * h), masks[h], v)
                };
                continue;
            }
            if let Some(b) = bias {
                v = _mm512_add_ps(v, b[h]);
            }
            if t.gelu {
                v = gelu16(v);
            }
            if let Some(r) = t.residual {
                v = _mm512_add_ps(v, unsafe {
                    _mm512_maskz_loadu_ps(masks[h], r.wrapping_add(i * t.ld + 16 * h))
                });
            }
            unsafe { _mm512_mask_storeu_ps(t.out.wrapping_add(i * t.ld + 16 * h), masks[h], v) };
        }
    }
}
