//! The native backend's GEMM: `y = epilogue(A W^T)` with W `[n, k]` in PyTorch's layout.
//!
//! W is packed once into panels of NR columns ([`PackedWeight`], cached on a weight tensor by
//! `linear`), A is packed per call into blocks of MR interleaved rows, optionally through a
//! LayerNorm on the way ([`Rows::Normed`]), and each MR x NR block of y is accumulated by one
//! thread, one fused multiply-add per k in ascending order (in registers, k in chunks of `KC`
//! whose partial sums wait in y), then finished in registers: `+ bias`, GELU, `+ residual`, in
//! that order. So every element is the same sequence of operations whatever the thread count
//! and whatever the block shape (AVX2 and AVX-512 machines agree bit for bit); only CPUs without
//! FMA differ.

use super::elementwise::gelu_f32;
pub use super::isa::Isa;
use crate::backend::CpuDevice;
use rayon::prelude::*;

/// The block shape of each instruction set's microkernel.
impl Isa {
    /// Rows of a block.
    pub fn mr(self) -> usize {
        match self {
            Isa::Avx512 => 12,
            Isa::Avx2 | Isa::Portable => 6,
        }
    }

    /// Columns of a block (the panel width).
    pub fn nr(self) -> usize {
        match self {
            Isa::Avx512 => 32,
            Isa::Avx2 | Isa::Portable => 16,
        }
    }
}

/// W `[n, k]` as panels: panel p holds, for each kk in order, the NR weights
/// `W[p*NR + j][kk]` (zero past n).
pub struct PackedWeight {
    n: usize,
    k: usize,
    isa: Isa,
    data: Vec<f32>,
    /// Where the panels start in `data`: at a 64-byte boundary, so no vector load of a panel
    /// row splits a cache line.
    start: usize,
}

/// Zeroed storage for `len` panel values whose first lies on a 64-byte boundary.
fn aligned_zeros(len: usize) -> (Vec<f32>, usize) {
    const ALIGN: usize = 64 / std::mem::size_of::<f32>();
    let data = vec![0.0f32; len + ALIGN];
    let start = data.as_ptr().align_offset(64).min(ALIGN);
    (data, start)
}

impl PackedWeight {
    /// # Panics
    /// If this CPU does not run `isa`'s kernels, or `w` is not `n * k` long.
    pub fn new(w: &[f32], n: usize, k: usize, isa: Isa) -> Self {
        assert_eq!(w.len(), n * k, "weight length");
        Self::with_panels(n, k, isa, |p, cols, panel| {
            let nr = isa.nr();
            for j in 0..cols {
                for (kk, &v) in w[(p * nr + j) * k..][..k].iter().enumerate() {
                    panel[kk * nr + j] = v;
                }
            }
        })
    }

    /// The same packing of W from its transpose `wt [k, n]` (W's columns as rows): each
    /// panel row is a contiguous copy.
    pub fn from_columns(wt: &[f32], n: usize, k: usize, isa: Isa) -> Self {
        assert_eq!(wt.len(), n * k, "weight length");
        Self::with_panels(n, k, isa, |p, cols, panel| {
            let nr = isa.nr();
            for (kk, dst) in panel.chunks_exact_mut(nr).enumerate() {
                dst[..cols].copy_from_slice(&wt[kk * n + p * nr..][..cols]);
            }
        })
    }

    /// Zeroed, aligned panels, each filled in parallel by `fill(p, cols, panel)` (`cols`: the
    /// real columns of panel p).
    fn with_panels(
        n: usize,
        k: usize,
        isa: Isa,
        fill: impl Fn(usize, usize, &mut [f32]) + Sync,
    ) -> Self {
        assert!(isa.runs_here(), "{isa:?} kernels on a CPU without them");
        let nr = isa.nr();
        let len = n.div_ceil(nr) * k * nr;
        let (mut data, start) = aligned_zeros(len);
        if k > 0 {
            data[start..][..len]
                .par_chunks_mut(k * nr)
                .enumerate()
                .for_each(|(p, panel)| fill(p, nr.min(n - p * nr), panel));
        }
        Self {
            n,
            k,
            isa,
            data,
            start,
        }
    }

    pub fn n(&self) -> usize {
        self.n
    }

    pub fn k(&self) -> usize {
        self.k
    }

    fn panel(&self, p: usize) -> &[f32] {
        let len = self.k * self.isa.nr();
        &self.data[self.start + p * len..][..len]
    }
}

/// The left operand, `[m, k]` row-major.
#[derive(Clone, Copy)]
pub enum Rows<'a> {
    Plain(&'a [f32]),
    /// The rows given as columns: `[k, m]`, the transpose of A.
    Columns(&'a [f32]),
    /// LayerNorm(x) over each row (PyTorch's, biased variance), computed while packing.
    Normed {
        x: &'a [f32],
        gamma: &'a [f32],
        beta: &'a [f32],
        eps: f32,
    },
}

/// What is applied to each accumulated element, in this order.
#[derive(Clone, Copy, Default)]
pub struct Epilogue<'a> {
    /// `[n]`.
    pub bias: Option<&'a [f32]>,
    pub gelu: bool,
    /// `[m, n]`, added last (the residual connection).
    pub residual: Option<&'a [f32]>,
}

/// Rows and columns of one parallel task (multiples of every MR and NR).
const TASK_ROWS: usize = 96;
const TASK_COLS: usize = 128;
/// The k of one pass over a task: a 256 x NR panel chunk (32 KiB at NR = 32) stays in L1 while
/// the task's row blocks stream past it. Between chunks the partial sums wait in y, exactly: an
/// f32 stored and loaded again is the same f32, so chunking changes no result.
const KC: usize = 256;

/// `y [m, n] = epilogue(rows W^T)`; every element of y is written.
pub fn gemm(cpu: &CpuDevice, rows: Rows, m: usize, w: &PackedWeight, epi: Epilogue, y: &mut [f32]) {
    let (n, k, isa) = (w.n, w.k, w.isa);
    assert_eq!(y.len(), m * n, "output length");
    if let Some(b) = epi.bias {
        assert_eq!(b.len(), n, "bias length");
    }
    if let Some(r) = epi.residual {
        assert_eq!(r.len(), m * n, "residual length");
    }
    if m == 0 || n == 0 {
        return;
    }
    let (mr, nr) = (isa.mr(), isa.nr());
    let mut packed_a = cpu.alloc::<f32>(m.div_ceil(mr) * mr * k);
    pack_rows(rows, m, k, mr, &mut packed_a);
    let tasks_n = n.div_ceil(TASK_COLS);
    let tasks = m.div_ceil(TASK_ROWS) * tasks_n;
    let out = SharedOut(y.as_mut_ptr());
    let a_blocks = &packed_a[..];
    (0..tasks).into_par_iter().for_each(|task| {
        let r0 = (task / tasks_n) * TASK_ROWS;
        let c0 = (task % tasks_n) * TASK_COLS;
        let chunks = k.div_ceil(KC).max(1);
        for chunk in 0..chunks {
            let (k0, kc) = (chunk * KC, KC.min(k - chunk * KC));
            for p in (c0 / nr)..(c0 + TASK_COLS).min(n).div_ceil(nr) {
                let panel = &w.panel(p)[k0 * nr..][..kc * nr];
                for i0 in (r0..(r0 + TASK_ROWS).min(m)).step_by(mr) {
                    let tile = Tile {
                        rows: mr.min(m - i0),
                        cols: nr.min(n - p * nr),
                        ld: n,
                        // SAFETY: task (r0, c0) is the only writer of rows r0.. and columns
                        // c0.. of its tile, and the block at (i0, p*NR) lies inside it and y.
                        out: unsafe { out.at(i0 * n + p * nr) },
                        bias: epi.bias.map(|b| b[p * nr..].as_ptr()),
                        residual: epi.residual.map(|r| r[i0 * n + p * nr..].as_ptr()),
                        gelu: epi.gelu,
                        first: chunk == 0,
                        last: chunk + 1 == chunks,
                    };
                    let a = &a_blocks[(i0 / mr) * mr * k + k0 * mr..][..kc * mr];
                    // SAFETY: `a` holds kc values of MR rows and `panel` kc rows of NR, the
                    // tile addresses `rows` x `cols` elements with stride ld inside y (and the
                    // residual), and each kernel runs only where its features were detected.
                    unsafe {
                        match isa {
                            #[cfg(target_arch = "x86_64")]
                            Isa::Avx512 => kernel_avx512(a, panel, kc, &tile),
                            #[cfg(target_arch = "x86_64")]
                            Isa::Avx2 => kernel_avx2(a, panel, kc, &tile),
                            _ => kernel_body::<6, 16, false>(a, panel, kc, &tile),
                        }
                    }
                }
            }
        }
    });
    cpu.recycle(packed_a);
}

/// y's base pointer, shared by tasks that write disjoint tiles.
#[derive(Clone, Copy)]
struct SharedOut(*mut f32);
// SAFETY: tasks write disjoint elements (see the call site) and y outlives the parallel loop.
unsafe impl Sync for SharedOut {}
unsafe impl Send for SharedOut {}

impl SharedOut {
    /// # Safety
    /// `offset` lies inside y.
    unsafe fn at(self, offset: usize) -> *mut f32 {
        unsafe { self.0.add(offset) }
    }
}

/// One block's place in y and its epilogue operands, already offset to the block.
struct Tile {
    rows: usize,
    cols: usize,
    /// Row stride of y and of the residual.
    ld: usize,
    out: *mut f32,
    bias: Option<*const f32>,
    residual: Option<*const f32>,
    gelu: bool,
    /// The first chunk of k starts from zero, later ones from the partial sums in y.
    first: bool,
    /// The last chunk applies the epilogue; earlier ones store the partial sums.
    last: bool,
}

/// Packs rows (through LayerNorm if asked) as blocks of MR interleaved rows:
/// `packed[b][kk][i] = A[b*MR + i][kk]`; past m the last row repeats (its products are
/// computed and dropped).
fn pack_rows(rows: Rows, m: usize, k: usize, mr: usize, packed: &mut [f32]) {
    match mr {
        12 => pack_blocks::<12>(rows, m, k, packed),
        6 => pack_blocks::<6>(rows, m, k, packed),
        _ => unreachable!("every instruction set's MR is listed"),
    }
}

fn pack_blocks<const MR: usize>(rows: Rows, m: usize, k: usize, packed: &mut [f32]) {
    if k == 0 {
        return;
    }
    packed
        .par_chunks_mut(MR * k)
        .enumerate()
        .for_each(|(blk, dst)| {
            let row = |i: usize| (blk * MR + i).min(m - 1);
            match rows {
                Rows::Plain(x) => {
                    let src: [&[f32]; MR] = std::array::from_fn(|i| &x[row(i) * k..][..k]);
                    for (kk, o) in dst.chunks_exact_mut(MR).enumerate() {
                        for i in 0..MR {
                            o[i] = src[i][kk];
                        }
                    }
                }
                Rows::Columns(at) => {
                    let r: [usize; MR] = std::array::from_fn(row);
                    for (kk, o) in dst.chunks_exact_mut(MR).enumerate() {
                        for i in 0..MR {
                            o[i] = at[kk * m + r[i]];
                        }
                    }
                }
                Rows::Normed {
                    x,
                    gamma,
                    beta,
                    eps,
                } => {
                    let src: [&[f32]; MR] = std::array::from_fn(|i| &x[row(i) * k..][..k]);
                    let stats: [(f32, f32); MR] = std::array::from_fn(|i| norm_stats(src[i], eps));
                    for (kk, o) in dst.chunks_exact_mut(MR).enumerate() {
                        for i in 0..MR {
                            let (mean, inv) = stats[i];
                            o[i] = (src[i][kk] - mean) * inv * gamma[kk] + beta[kk];
                        }
                    }
                }
            }
        });
}

/// Lanes of the partial sums in [`norm_stats`]: fixed, so every instruction set sums in the same
/// order.
const LANES: usize = 16;

/// A row's mean and 1/sqrt(biased variance + eps). The mean is taken shifted by the row's
/// first element (as norm.wgsl), both sums in 16 fixed lanes combined pairwise.
#[inline]
pub fn norm_stats(x: &[f32], eps: f32) -> (f32, f32) {
    let d = x.len();
    if d == 0 {
        return (0.0, 1.0 / eps.sqrt());
    }
    let shift = x[0];
    let mean = shift + lane_sum(x, |v| v - shift) / d as f32;
    let var = lane_sum(x, |v| (v - mean) * (v - mean)) / d as f32;
    (mean, 1.0 / (var + eps).sqrt())
}

#[inline(always)]
fn lane_sum(x: &[f32], f: impl Fn(f32) -> f32) -> f32 {
    let mut acc = [0.0f32; LANES];
    let chunks = x.chunks_exact(LANES);
    let tail = chunks.remainder();
    for c in chunks {
        for l in 0..LANES {
            acc[l] += f(c[l]);
        }
    }
    for (a, &v) in acc.iter_mut().zip(tail) {
        *a += f(v);
    }
    let mut width = LANES;
    while width > 1 {
        width /= 2;
        for l in 0..width {
            acc[l] += acc[l + width];
        }
    }
    acc[0]
}

/// The microkernel for any block shape, written once: the portable build and the AVX2 one
/// compile it. The accumulators are a local array so they stay in registers.
#[inline(always)]
unsafe fn kernel_body<const MR: usize, const NR: usize, const FMA: bool>(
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
                acc[i][j] = if FMA {
                    av.mul_add(wv[j], acc[i][j])
                } else {
                    acc[i][j] + av * wv[j]
                };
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

#[cfg(target_arch = "x86_64")]
#[target_feature(enable = "avx2,fma")]
unsafe fn kernel_avx2(a: &[f32], panel: &[f32], k: usize, t: &Tile) {
    // SAFETY: forwarded from the caller.
    unsafe { kernel_body::<6, 16, true>(a, panel, k, t) }
}

/// The AVX-512 build with intrinsics: LLVM prefers 256-bit vectors on these CPUs and would not
/// use the zmm registers from the generic body. Same operations per element as the others.
#[cfg(target_arch = "x86_64")]
#[target_feature(enable = "avx512f")]
unsafe fn kernel_avx512(a: &[f32], panel: &[f32], k: usize, t: &Tile) {
    use std::arch::x86_64::*;
    const MR: usize = 12;
    let (a, panel) = (&a[..k * MR], &panel[..k * 32]);
    let lanes = |from: usize| -> __mmask16 {
        let n = t.cols.saturating_sub(from).min(16);
        ((1u32 << n) - 1) as __mmask16
    };
    let masks = [lanes(0), lanes(16)];
    let mut c = [[_mm512_setzero_ps(); 2]; MR];
    if !t.first {
        for (i, ci) in c.iter_mut().enumerate().take(t.rows) {
            for (h, v) in ci.iter_mut().enumerate() {
                // SAFETY: the kept lanes lie inside y (see below).
                *v = unsafe {
                    _mm512_maskz_loadu_ps(masks[h], t.out.wrapping_add(i * t.ld + 16 * h))
                };
            }
        }
    }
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

/// [`gelu_f32`] on 16 lanes, operation for operation (so bit for bit).
#[cfg(target_arch = "x86_64")]
#[target_feature(enable = "avx512f")]
fn gelu16(x: std::arch::x86_64::__m512) -> std::arch::x86_64::__m512 {
    use std::arch::x86_64::*;
    let s = _mm512_set1_ps;
    // erfc(z) of z = -x/sqrt 2 (see `erfc_f32`).
    let z = _mm512_mul_ps(s(-std::f32::consts::FRAC_1_SQRT_2), x);
    let za = _mm512_abs_ps(z);
    let t = _mm512_div_ps(s(1.0), _mm512_add_ps(s(1.0), _mm512_mul_ps(s(0.5), za)));
    let mut poly = s(0.170_872_77);
    for c in [
        -0.822_152_23,
        1.488_515_9,
        -1.135_204,
        0.278_868_07,
        -0.186_288_06,
        0.096_784_18,
        0.374_091_96,
        1.000_023_7,
        -1.265_512_2,
    ] {
        poly = _mm512_add_ps(s(c), _mm512_mul_ps(t, poly));
    }
    let arg = _mm512_add_ps(_mm512_mul_ps(_mm512_sub_ps(s(0.0), za), za), poly);
    let r = _mm512_mul_ps(t, exp16(arg));
    let negative = _mm512_cmp_ps_mask::<_CMP_LT_OQ>(z, s(0.0));
    let erfc = _mm512_mask_blend_ps(negative, r, _mm512_sub_ps(s(2.0), r));
    _mm512_mul_ps(_mm512_mul_ps(s(0.5), x), erfc)
}

/// `exp_f32` on 16 lanes, operation for operation.
#[cfg(target_arch = "x86_64")]
#[target_feature(enable = "avx512f")]
fn exp16(x: std::arch::x86_64::__m512) -> std::arch::x86_64::__m512 {
    use std::arch::x86_64::*;
    let s = _mm512_set1_ps;
    const ROUND: f32 = 12_582_912.0;
    let xc = _mm512_min_ps(_mm512_max_ps(x, s(-87.0)), s(88.0));
    let shifted = _mm512_add_ps(_mm512_mul_ps(xc, s(std::f32::consts::LOG2_E)), s(ROUND));
    let n = _mm512_sub_ps(shifted, s(ROUND));
    let n_int = _mm512_sub_epi32(
        _mm512_castps_si512(shifted),
        _mm512_set1_epi32(ROUND.to_bits() as i32),
    );
    let r = _mm512_sub_ps(
        _mm512_sub_ps(xc, _mm512_mul_ps(n, s(0.693_359_4))),
        _mm512_mul_ps(n, s(-2.121_944_4e-4)),
    );
    let mut p = s(1.0 / 720.0);
    for c in [1.0 / 120.0, 1.0 / 24.0, 1.0 / 6.0, 0.5, 1.0, 1.0] {
        p = _mm512_add_ps(s(c), _mm512_mul_ps(r, p));
    }
    let scale = _mm512_castsi512_ps(_mm512_slli_epi32::<23>(_mm512_add_epi32(
        n_int,
        _mm512_set1_epi32(127),
    )));
    let below = _mm512_cmp_ps_mask::<_CMP_LT_OQ>(x, s(-87.0));
    _mm512_mask_blend_ps(below, _mm512_mul_ps(p, scale), s(0.0))
}

#[cfg(test)]
mod tests {
    use super::*;

    /// Deterministic values of a few magnitudes, signs and exact zeros.
    fn values(n: usize, salt: u32) -> Vec<f32> {
        (0..n as u32)
            .map(|i| {
                let h = (i.wrapping_mul(2_654_435_761) ^ salt.wrapping_mul(40_503)) % 20_011;
                (h as f32 / 20_011.0 - 0.5) * if h.is_multiple_of(7) { 9.0 } else { 2.0 }
            })
            .collect()
    }

    fn run(isa: Isa, rows: Rows, [m, n, k]: [usize; 3], epi: Epilogue, w: &[f32]) -> Vec<f32> {
        let mut y = vec![f32::NAN; m * n];
        gemm(
            &CpuDevice::default(),
            rows,
            m,
            &PackedWeight::new(w, n, k, isa),
            epi,
            &mut y,
        );
        y
    }

    /// Every instruction set with FMA gives the same bits, for every epilogue and operand form
    /// (the portable build has no FMA and is checked against the f64 reference instead).
    #[test]
    fn avx512_and_avx2_agree_bit_for_bit() {
        if !(Isa::Avx512.runs_here() && Isa::Avx2.runs_here()) {
            return;
        }
        for [m, n, k] in [[1, 1, 1], [13, 33, 7], [25, 70, 300], [40, 16, 600]] {
            let (x, w) = (values(m * k, 1), values(n * k, 2));
            let (bias, res) = (values(n, 3), values(m * n, 4));
            let (gamma, beta) = (values(k, 5), values(k, 6));
            let xt: Vec<f32> = (0..m * k).map(|i| x[(i % m) * k + i / m]).collect();
            let forms = [
                Rows::Plain(&x),
                Rows::Columns(&xt),
                Rows::Normed {
                    x: &x,
                    gamma: &gamma,
                    beta: &beta,
                    eps: 1e-5,
                },
            ];
            for rows in forms {
                let epi = Epilogue {
                    bias: Some(&bias),
                    gelu: true,
                    residual: Some(&res),
                };
                let a = run(Isa::Avx512, rows, [m, n, k], epi, &w);
                let b = run(Isa::Avx2, rows, [m, n, k], epi, &w);
                assert!(
                    a.iter().all(|v| v.is_finite()),
                    "{m}x{n}x{k}: unwritten elements"
                );
                let same = a.iter().zip(&b).all(|(p, q)| p.to_bits() == q.to_bits());
                assert!(same, "{m}x{n}x{k}: AVX-512 and AVX2 differ");
            }
        }
    }

    #[test]
    fn the_vector_gelu_is_the_scalar_one_bit_for_bit() {
        #[cfg(target_arch = "x86_64")]
        if Isa::detect() == Isa::Avx512 {
            use std::arch::x86_64::*;
            let mut xs = values(1 << 16, 9);
            xs.extend([
                0.0, -0.0, 1e-30, -1e-30, 8.0, -8.0, 12.0, -12.0, 90.0, -90.0, 1e30,
            ]);
            for chunk in xs.chunks(16) {
                let mut lanes = [0.0f32; 16];
                lanes[..chunk.len()].copy_from_slice(chunk);
                let mut out = [0.0f32; 16];
                // SAFETY: AVX-512F was detected; both arrays hold 16 f32.
                unsafe {
                    let v = gelu16(_mm512_loadu_ps(lanes.as_ptr()));
                    _mm512_storeu_ps(out.as_mut_ptr(), v);
                }
                for (&x, &g) in lanes.iter().zip(&out) {
                    assert_eq!(g.to_bits(), gelu_f32(x).to_bits(), "gelu({x:e})");
                }
            }
        }
    }
}
