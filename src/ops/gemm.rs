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

mod kernels;

pub use super::isa::Isa;
use crate::backend::CpuDevice;
#[cfg(target_arch = "x86_64")]
use kernels::{kernel_avx2, kernel_avx512};
use kernels::{kernel_body, Tile};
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
    let (n, k, mr) = (w.n, w.k, w.isa.mr());
    check_operands(m, w, epi, y);
    if m == 0 || n == 0 {
        return;
    }
    let mut packed_a = cpu.alloc::<f32>(m.div_ceil(mr) * mr * k);
    pack_rows(rows, m, k, mr, &mut packed_a);
    let tasks_n = n.div_ceil(TASK_COLS);
    let tasks = m.div_ceil(TASK_ROWS) * tasks_n;
    let out = SharedOut(y.as_mut_ptr());
    let a_blocks = &packed_a[..];
    (0..tasks).into_par_iter().for_each(|task| {
        let r0 = (task / tasks_n) * TASK_ROWS;
        let c0 = (task % tasks_n) * TASK_COLS;
        let block = Block {
            rows: TASK_ROWS.min(m - r0),
            cols: c0..(c0 + TASK_COLS).min(n),
            a: &a_blocks[r0 / mr * mr * k..],
            // SAFETY: task (r0, c0) is the only writer of rows r0.. and columns c0.. of its
            // block, which lies inside y.
            out: unsafe { out.at(r0 * n) },
            residual: epi.residual.map(|r| &r[r0 * n..]),
        };
        // SAFETY: as above; `block.a` holds the packed rows from r0 on.
        unsafe { run_block(w, epi, &block) };
    });
    cpu.recycle(packed_a);
}

fn check_operands(m: usize, w: &PackedWeight, epi: Epilogue, y: &[f32]) {
    assert_eq!(y.len(), m * w.n, "output length");
    if let Some(b) = epi.bias {
        assert_eq!(b.len(), w.n, "bias length");
    }
    if let Some(r) = epi.residual {
        assert_eq!(r.len(), m * w.n, "residual length");
    }
}

/// Rows of one task of [`feed_forward`]: 16 blocks of the AVX2 kernel's 6 rows, 8 of the
/// AVX-512 kernel's 12. The task's hidden rows (96 x 4d) stay in the core's L2 cache between
/// the two GEMMs, instead of a whole `[m, 4d]` activation going out to memory, back in to be
/// packed, out and in again.
pub const FF_ROWS: usize = 96;
/// Tasks a thread takes at least before the row tasks pay (fewer leave a core idle at the end
/// and the two-layer path wins).
pub const FF_TASKS_PER_THREAD: usize = 8;

/// The pre-norm feed-forward block `y = x + (GELU(LN(x) W1^T + b1) W2^T + b2)` in tasks of
/// [`FF_ROWS`] rows, each running both GEMMs for its rows: x and y `[m, d]`, W1 `[h, d]`, W2
/// `[d, h]`. Each element is the same sequence of operations as [`gemm`] for the first
/// product (LayerNorm in the packing, bias and GELU in the epilogue) and then for the second
/// (bias, residual x), so the result is the two calls' bit for bit.
pub fn feed_forward(
    x: &[f32],
    m: usize,
    (gamma, beta, eps): (&[f32], &[f32], f32),
    (w1, b1): (&PackedWeight, &[f32]),
    (w2, b2): (&PackedWeight, &[f32]),
    y: &mut [f32],
) {
    let (d, h, mr) = (w1.k, w1.n, w1.isa.mr());
    assert!(
        w2.k == h && w2.n == d && w2.isa == w1.isa,
        "W2 must be [d, h] for W1 [h, d]"
    );
    assert_eq!(x.len(), m * d, "input length");
    assert_eq!((gamma.len(), beta.len()), (d, d), "norm length");
    let first = Epilogue {
        bias: Some(b1),
        gelu: true,
        residual: None,
    };
    let second = Epilogue {
        bias: Some(b2),
        gelu: false,
        residual: Some(x),
    };
    check_operands(m, w2, second, y);
    assert_eq!(b1.len(), h, "bias length");
    if m == 0 || d == 0 {
        return;
    }
    let out = SharedOut(y.as_mut_ptr());
    let blocks = FF_ROWS.div_ceil(mr) * mr;
    (0..m.div_ceil(FF_ROWS)).into_par_iter().for_each_init(
        || {
            (
                vec![0.0f32; blocks * d],
                vec![0.0f32; FF_ROWS * h],
                vec![0.0f32; blocks * h],
            )
        },
        |(a, hidden, packed), task| {
            let (r0, rows) = (task * FF_ROWS, FF_ROWS.min(m - task * FF_ROWS));
            let x_rows = &x[r0 * d..][..rows * d];
            let normed = Rows::Normed {
                x: x_rows,
                gamma,
                beta,
                eps,
            };
            let a = &mut a[..rows.div_ceil(mr) * mr * d];
            let (hidden, packed) = (
                &mut hidden[..rows * h],
                &mut packed[..rows.div_ceil(mr) * mr * h],
            );
            pack_blocks(normed, rows, d, mr, a);
            let block = Block {
                rows,
                cols: 0..h,
                a,
                out: hidden.as_mut_ptr(),
                residual: None,
            };
            // SAFETY: the task's own hidden rows, `rows` x h.
            unsafe { run_block(w1, first, &block) };
            pack_blocks(Rows::Plain(hidden), rows, h, mr, packed);
            let block = Block {
                rows,
                cols: 0..d,
                a: packed,
                // SAFETY: task r0 is the only writer of y's rows r0..r0 + rows.
                out: unsafe { out.at(r0 * d) },
                residual: second.residual.map(|r| &r[r0 * d..]),
            };
            // SAFETY: as above.
            unsafe { run_block(w2, second, &block) };
        },
    );
}

/// One task's part of y: `rows` rows from its first, columns `cols` (from a panel boundary),
/// with `a` the rows' packed blocks and `out` and `residual` at the first row (stride n).
struct Block<'a> {
    rows: usize,
    cols: std::ops::Range<usize>,
    a: &'a [f32],
    out: *mut f32,
    residual: Option<&'a [f32]>,
}

/// Each k chunk, each panel of the block's columns, each MR-row block of its rows through the
/// microkernel: the panel chunk stays in L1 while the row blocks stream past it.
///
/// # Safety
/// `b.out` addresses `b.rows` rows of stride `w.n` that only this call writes in `b.cols`;
/// `b.cols` starts on a panel boundary and ends on one or at n (the panels write whole NR
/// columns from their first, up to n); the residual, if any, holds those rows and columns.
unsafe fn run_block(w: &PackedWeight, epi: Epilogue, b: &Block) {
    let (n, k, isa) = (w.n, w.k, w.isa);
    let (mr, nr) = (isa.mr(), isa.nr());
    debug_assert!(
        b.cols.start.is_multiple_of(nr) && (b.cols.end.is_multiple_of(nr) || b.cols.end == n),
        "a block's columns run from panel to panel"
    );
    debug_assert!(
        b.rows == 0
            || b.residual
                .is_none_or(|r| r.len() >= (b.rows - 1) * n + b.cols.end)
    );
    let chunks = k.div_ceil(KC).max(1);
    for chunk in 0..chunks {
        let (k0, kc) = (chunk * KC, KC.min(k - chunk * KC));
        for p in (b.cols.start / nr)..b.cols.end.div_ceil(nr) {
            let panel = &w.panel(p)[k0 * nr..][..kc * nr];
            for i0 in (0..b.rows).step_by(mr) {
                let tile = Tile {
                    rows: mr.min(b.rows - i0),
                    cols: nr.min(n - p * nr),
                    ld: n,
                    // SAFETY: the tile at (i0, p*NR) lies inside the block (see above).
                    out: unsafe { b.out.add(i0 * n + p * nr) },
                    bias: epi.bias.map(|v| v[p * nr..].as_ptr()),
                    residual: b.residual.map(|r| r[i0 * n + p * nr..].as_ptr()),
                    gelu: epi.gelu,
                    first: chunk == 0,
                    last: chunk + 1 == chunks,
                };
                let a = &b.a[(i0 / mr) * mr * k + k0 * mr..][..kc * mr];
                // SAFETY: `a` holds kc values of MR rows and `panel` kc rows of NR, the
                // tile addresses `rows` x `cols` elements with stride ld inside y (and the
                // residual), and each kernel runs only where its features were detected.
                unsafe {
                    match isa {
                        #[cfg(target_arch = "x86_64")]
                        Isa::Avx512 => kernel_avx512(a, panel, kc, &tile),
                        #[cfg(target_arch = "x86_64")]
                        Isa::Avx2 => kernel_avx2(a, panel, kc, &tile),
                        _ => kernel_body::<6, 16>(a, panel, kc, &tile),
                    }
                }
            }
        }
    }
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

/// Packs rows (through LayerNorm if asked) as blocks of MR interleaved rows:
/// `packed[b][kk][i] = A[b*MR + i][kk]`; past m the last row repeats (its products are
/// computed and dropped). Blocks in parallel.
fn pack_rows(rows: Rows, m: usize, k: usize, mr: usize, packed: &mut [f32]) {
    if k > 0 {
        packed
            .par_chunks_mut(mr * k)
            .enumerate()
            .for_each(|(blk, dst)| pack_block(rows, m, k, mr, blk, dst));
    }
}

/// [`pack_rows`] on the calling thread (one task's rows).
fn pack_blocks(rows: Rows, m: usize, k: usize, mr: usize, packed: &mut [f32]) {
    if k > 0 {
        for (blk, dst) in packed.chunks_exact_mut(mr * k).enumerate() {
            pack_block(rows, m, k, mr, blk, dst);
        }
    }
}

/// Block `blk` of [`pack_rows`] into `dst` (MR * k values).
fn pack_block(rows: Rows, m: usize, k: usize, mr: usize, blk: usize, dst: &mut [f32]) {
    match mr {
        12 => pack_block_of::<12>(rows, m, k, blk, dst),
        6 => pack_block_of::<6>(rows, m, k, blk, dst),
        _ => unreachable!("every instruction set's MR is listed"),
    }
}

fn pack_block_of<const MR: usize>(rows: Rows, m: usize, k: usize, blk: usize, dst: &mut [f32]) {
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

#[cfg(test)]
mod tests {
    use super::*;
    use crate::ops::math::gelu_f32;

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

    /// What every FMA kernel must give, element by element: one fused multiply-add per k in
    /// ascending order from zero, then `+ bias`, GELU, `+ residual` (normed rows as the
    /// packing computes them).
    fn scalar_chain(rows: Rows, [m, n, k]: [usize; 3], epi: Epilogue, w: &[f32]) -> Vec<f32> {
        let a = |i: usize, kk: usize| match rows {
            Rows::Plain(x) => x[i * k + kk],
            Rows::Columns(xt) => xt[kk * m + i],
            Rows::Normed {
                x,
                gamma,
                beta,
                eps,
            } => {
                let (mean, inv) = norm_stats(&x[i * k..][..k], eps);
                (x[i * k + kk] - mean) * inv * gamma[kk] + beta[kk]
            }
        };
        let mut y = vec![0.0f32; m * n];
        for i in 0..m {
            for j in 0..n {
                let mut v = (0..k).fold(0.0f32, |acc, kk| a(i, kk).mul_add(w[j * k + kk], acc));
                if let Some(b) = epi.bias {
                    v += b[j];
                }
                if epi.gelu {
                    v = gelu_f32(v);
                }
                if let Some(r) = epi.residual {
                    v += r[i * n + j];
                }
                y[i * n + j] = v;
            }
        }
        y
    }

    /// Every instruction set with FMA gives the scalar chain's bits, for every epilogue and
    /// operand form, on shapes that leave edge blocks in both directions and chunk k; the
    /// portable build (no FMA) comes within rounding of it.
    #[test]
    fn every_fma_kernel_gives_the_scalar_chain_bit_for_bit() {
        let isas: Vec<Isa> = [Isa::Avx512, Isa::Avx2]
            .into_iter()
            .filter(|isa| isa.runs_here())
            .collect();
        for [m, n, k] in [
            [1, 1, 1],
            [13, 33, 7],
            [25, 70, 300],
            [40, 16, 600],
            [7, 9, 0],
        ] {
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
            let epilogues = [
                Epilogue::default(),
                Epilogue {
                    bias: Some(&bias),
                    gelu: true,
                    residual: Some(&res),
                },
            ];
            for (rows, epi) in forms
                .iter()
                .flat_map(|r| epilogues.iter().map(move |e| (*r, *e)))
            {
                let want = scalar_chain(rows, [m, n, k], epi, &w);
                for &isa in &isas {
                    let got = run(isa, rows, [m, n, k], epi, &w);
                    let same = got
                        .iter()
                        .zip(&want)
                        .all(|(p, q)| p.to_bits() == q.to_bits());
                    assert!(same, "{isa:?} {m}x{n}x{k}: not the scalar chain's bits");
                }
                // Multiply-then-add rounds once more per k: within 1e-4 of the sum's scale
                // (|values| <= 4.5 and k <= 600, so 600 extra roundings of ~6e-8 relative
                // stay below it).
                let got = run(Isa::Portable, rows, [m, n, k], epi, &w);
                for (p, q) in got.iter().zip(&want) {
                    assert!(
                        (p - q).abs() <= 1e-4 * (1.0 + q.abs()),
                        "portable {m}x{n}x{k}: {p} against {q}"
                    );
                }
            }
        }
    }
}
