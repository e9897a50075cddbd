//! Linear layer `y = x W^T + b` with an optional fused GELU (`shaders/linear.wgsl`).
//! x `[m, k]`, W `[n, k]` (PyTorch's layout), b `[n]`, y `[m, n]`.

use super::{with_last, Activation};
use crate::backend::tensor::Tensor;
use crate::backend::{check_binding, device_range, device_rows, host};
use crate::backend::{CpuDevice, Device};
use crate::error::shape_err;
use crate::error::Result;
use crate::gpu::{Access, GpuContext, Kernel};
use crate::ops::elementwise::gelu_in_place;
use crate::shaders;
use rayon::prelude::*;

pub(crate) fn run(
    dev: &Device,
    x: &Tensor,
    w: &Tensor,
    b: Option<&Tensor>,
    act: Activation,
) -> Result<Tensor> {
    let (m, k) = (x.rows(), x.last_dim());
    if w.shape().len() != 2 || w.shape()[1] != k {
        return Err(shape_err!(
            "linear",
            "weight {:?} does not match input {:?}: expected [n, {k}]",
            w.shape(),
            x.shape()
        ));
    }
    let n = w.shape()[0];
    if let Some(b) = b {
        if b.shape() != [n] {
            return Err(shape_err!("linear", "bias {:?} should be [{n}]", b.shape()));
        }
    }
    let shape = with_last(x.shape(), n);
    match dev {
        Device::Cpu(cpu) => {
            let bias = b.map(|b| host("linear", b)).transpose()?;
            let y = native(
                cpu,
                host("linear", x)?,
                host("linear", w)?,
                bias,
                [m, n, k],
                act,
            );
            Ok(cpu.tensor(shape, y))
        }
        Device::Gpu(ctx) => gpu(ctx, x, w, b, [m, n, k], act, shape),
    }
}

// ---------------------------------------------------------------------------------------------
// WGSL dispatch

static LINEAR: Kernel = Kernel {
    shader: &shaders::LINEAR,
    entry: "linear",
    bindings: &[Access::Read, Access::Read, Access::Read, Access::ReadWrite],
};

/// The output tile of one workgroup (`TILE` in linear.wgsl).
const TILE: usize = 64;

#[repr(C)]
#[derive(Clone, Copy, bytemuck::Pod, bytemuck::Zeroable)]
struct Params {
    m: u32,
    n: u32,
    k: u32,
    flags: u32,
}

fn gpu(
    ctx: &GpuContext,
    x: &Tensor,
    w: &Tensor,
    b: Option<&Tensor>,
    [m, n, k]: [usize; 3],
    act: Activation,
    shape: Vec<usize>,
) -> Result<Tensor> {
    check_binding("linear", ctx, "weight", w)?;
    let y = Device::output_gpu(ctx, &shape);
    let w_range = device_range("linear", w)?;
    // Without a bias the kernel never reads binding 3; bind the weight there.
    let b_range = match b {
        Some(b) => device_range("linear", b)?,
        None => w_range.clone(),
    };
    let flags = b.is_some() as u32 | ((act == Activation::Gelu) as u32) << 1;
    let max_rows = ctx.limits().max_compute_workgroups_per_dimension as usize * TILE;
    for rows in ctx.row_chunks(m, &[(k * 4) as u64, (n * 4) as u64], max_rows) {
        let params = Params {
            m: rows.len() as u32,
            n: n as u32,
            k: k as u32,
            flags,
        };
        let buffers = [
            device_rows("linear", x, rows.clone())?,
            w_range.clone(),
            b_range.clone(),
            device_rows("linear", &y, rows.clone())?,
        ];
        let groups = [n.div_ceil(TILE) as u32, rows.len().div_ceil(TILE) as u32, 1];
        ctx.dispatch(&LINEAR, &params, &buffers, groups);
    }
    Ok(y)
}

// ---------------------------------------------------------------------------------------------
// Native twin: a register-blocked GEMM. W is packed once per call into panels of NR columns so
// the microkernel reads NR contiguous weights per k; each MR x NR block of y is accumulated over
// the whole of k in registers by exactly one thread, one fused multiply-add per k in ascending
// order. So every element is the same sequence of FMAs whatever the thread count and whatever
// the panel width (AVX2 and AVX-512 machines agree bit for bit); only CPUs without FMA differ.

/// Rows of the microkernel's block.
const MR: usize = 6;
/// Rows and columns of one parallel task (multiples of MR and of both panel widths).
const TASK_ROWS: usize = 48;
const TASK_COLS: usize = 128;

/// acc[i][j] = sum_kk rows[i][kk] * panel[kk][j], in ascending kk.
type Microkernel<const NR: usize> = fn(&[&[f32]; MR], &[f32], usize) -> [[f32; NR]; MR];

fn native(
    cpu: &CpuDevice,
    x: &[f32],
    w: &[f32],
    b: Option<&[f32]>,
    mnk: [usize; 3],
    act: Activation,
) -> Vec<f32> {
    #[cfg(target_arch = "x86_64")]
    {
        if std::arch::is_x86_feature_detected!("avx512f") {
            // SAFETY (all three): the features the kernels are compiled for were detected.
            return gemm::<32>(
                cpu,
                |r, p, k| unsafe { microkernel_avx512(r, p, k) },
                x,
                w,
                b,
                mnk,
                act,
            );
        }
        if is_x86_feature_detected!("avx2") && is_x86_feature_detected!("fma") {
            return gemm::<16>(
                cpu,
                |r, p, k| unsafe { microkernel_avx2(r, p, k) },
                x,
                w,
                b,
                mnk,
                act,
            );
        }
    }
    gemm::<16>(cpu, microkernel_body::<16, false>, x, w, b, mnk, act)
}

#[allow(clippy::too_many_arguments)]
fn gemm<const NR: usize>(
    cpu: &CpuDevice,
    kernel: Microkernel<NR>,
    x: &[f32],
    w: &[f32],
    b: Option<&[f32]>,
    [m, n, k]: [usize; 3],
    act: Activation,
) -> Vec<f32> {
    let mut y = cpu.alloc::<f32>(m * n);
    if m == 0 || n == 0 {
        return y;
    }
    // packed[p][kk][j] = w[p*NR + j][kk], zero-padded past n.
    let panels = n.div_ceil(NR);
    let mut packed = vec![0.0f32; panels * k * NR];
    if k > 0 {
        packed
            .par_chunks_mut(k * NR)
            .enumerate()
            .for_each(|(p, panel)| {
                for j in 0..NR.min(n - p * NR) {
                    let row = &w[(p * NR + j) * k..][..k];
                    for (kk, &v) in row.iter().enumerate() {
                        panel[kk * NR + j] = v;
                    }
                }
            });
    }
    let zeros = vec![0.0f32; k];
    let tasks_n = n.div_ceil(TASK_COLS);
    let tasks = m.div_ceil(TASK_ROWS) * tasks_n;
    let out = SharedOut(y.as_mut_ptr());
    (0..tasks).into_par_iter().for_each(|task| {
        let r0 = (task / tasks_n) * TASK_ROWS;
        let c0 = (task % tasks_n) * TASK_COLS;
        for p in (c0 / NR)..((c0 + TASK_COLS).min(n)).div_ceil(NR) {
            let panel = &packed[p * k * NR..][..k * NR];
            let cols = NR.min(n - p * NR);
            for i0 in (r0..(r0 + TASK_ROWS).min(m)).step_by(MR) {
                let rows: [&[f32]; MR] = std::array::from_fn(|i| {
                    if i0 + i < m {
                        &x[(i0 + i) * k..][..k]
                    } else {
                        &zeros[..]
                    }
                });
                let mut acc = kernel(&rows, panel, k);
                for (i, acc_row) in acc.iter_mut().enumerate().take(m - i0) {
                    let acc_row = &mut acc_row[..cols];
                    if let Some(b) = b {
                        for (a, &bias) in acc_row.iter_mut().zip(&b[p * NR..]) {
                            *a += bias;
                        }
                    }
                    if act == Activation::Gelu {
                        gelu_in_place(acc_row);
                    }
                    // SAFETY: task (r0, c0) is the only writer of rows r0.. and columns c0..
                    // of its tile, and row i0 + i, columns p*NR.. lie inside it and inside y.
                    unsafe { out.write_row((i0 + i) * n + p * NR, acc_row) };
                }
            }
        }
    });
    y
}

/// y's base pointer, shared by tasks that write disjoint tiles.
struct SharedOut(*mut f32);
// SAFETY: tasks write disjoint elements (see the call site) and y outlives the parallel loop.
unsafe impl Sync for SharedOut {}
unsafe impl Send for SharedOut {}

impl SharedOut {
    /// # Safety
    /// `start..start + v.len()` is inside y and no other thread writes those elements.
    unsafe fn write_row(&self, start: usize, v: &[f32]) {
        unsafe { std::ptr::copy_nonoverlapping(v.as_ptr(), self.0.add(start), v.len()) }
    }
}

/// The microkernel, written once; the wrappers below compile it for each instruction set. The
/// accumulators are a local array so they stay in registers (6 x NR/8 or NR/16 vectors).
#[inline(always)]
fn microkernel_body<const NR: usize, const FMA: bool>(
    rows: &[&[f32]; MR],
    panel: &[f32],
    k: usize,
) -> [[f32; NR]; MR] {
    let panel = &panel[..k * NR];
    let rows: [&[f32]; MR] = std::array::from_fn(|i| &rows[i][..k]);
    let mut acc = [[0.0f32; NR]; MR];
    for (kk, wv) in panel.chunks_exact(NR).enumerate() {
        for i in 0..MR {
            let a = rows[i][kk];
            for j in 0..NR {
                acc[i][j] = if FMA {
                    a.mul_add(wv[j], acc[i][j])
                } else {
                    acc[i][j] + a * wv[j]
                };
            }
        }
    }
    acc
}

#[cfg(target_arch = "x86_64")]
#[target_feature(enable = "avx2,fma")]
fn microkernel_avx2(rows: &[&[f32]; MR], panel: &[f32], k: usize) -> [[f32; 16]; MR] {
    microkernel_body::<16, true>(rows, panel, k)
}

/// The AVX-512 build with intrinsics: LLVM prefers 256-bit vectors on these CPUs and would not
/// use the zmm registers from the generic body. Same FMA sequence per element as the others.
#[cfg(target_arch = "x86_64")]
#[target_feature(enable = "avx512f")]
fn microkernel_avx512(rows: &[&[f32]; MR], panel: &[f32], k: usize) -> [[f32; 32]; MR] {
    use std::arch::x86_64::*;
    let panel = &panel[..k * 32];
    let rows: [&[f32]; MR] = std::array::from_fn(|i| &rows[i][..k]);
    let mut c = [[_mm512_setzero_ps(); 2]; MR];
    for (kk, wv) in panel.chunks_exact(32).enumerate() {
        // SAFETY: `wv` holds 32 f32, read as two unaligned 16-lane vectors.
        let (w0, w1) = unsafe {
            (
                _mm512_loadu_ps(wv.as_ptr()),
                _mm512_loadu_ps(wv.as_ptr().add(16)),
            )
        };
        for i in 0..MR {
            let a = _mm512_set1_ps(rows[i][kk]);
            c[i][0] = _mm512_fmadd_ps(a, w0, c[i][0]);
            c[i][1] = _mm512_fmadd_ps(a, w1, c[i][1]);
        }
    }
    let mut out = [[0.0f32; 32]; MR];
    for (o, ci) in out.iter_mut().zip(&c) {
        // SAFETY: each output row holds 32 f32.
        unsafe {
            _mm512_storeu_ps(o.as_mut_ptr(), ci[0]);
            _mm512_storeu_ps(o.as_mut_ptr().add(16), ci[1]);
        }
    }
    out
}

// ---------------------------------------------------------------------------------------------
// Reference

/// f64 reference: y = x W^T + b (then GELU), accumulated in f64.
pub fn reference(
    x: &[f32],
    w: &[f32],
    b: Option<&[f32]>,
    [m, n, k]: [usize; 3],
    act: Activation,
) -> Vec<f64> {
    let mut y = vec![0.0f64; m * n];
    for r in 0..m {
        for c in 0..n {
            let mut s = b.map_or(0.0, |b| b[c] as f64);
            for kk in 0..k {
                s += x[r * k + kk] as f64 * w[c * k + kk] as f64;
            }
            y[r * n + c] = match act {
                Activation::None => s,
                Activation::Gelu => super::elementwise::gelu_f64(s),
            };
        }
    }
    y
}

// ---------------------------------------------------------------------------------------------
// Backward (native backend; the WGSL twins are a later issue)

/// Gradients of y = act(x W^T + b).
pub struct LinearGrads {
    /// `[m, k]`.
    pub dx: Vec<f32>,
    /// `[n, k]`.
    pub dw: Vec<f32>,
    /// `[n]`.
    pub db: Vec<f32>,
}

/// `[rows, cols]` -> `[cols, rows]`.
pub fn transpose(a: &[f32], rows: usize, cols: usize) -> Vec<f32> {
    let mut t = vec![0.0f32; a.len()];
    if rows == 0 || cols == 0 {
        return t;
    }
    t.par_chunks_mut(rows).enumerate().for_each(|(c, out)| {
        for (r, o) in out.iter_mut().enumerate() {
            *o = a[r * cols + c];
        }
    });
    t
}

/// Backward of [`Device::linear`] on host data: `z` is the pre-activation x W^T + b (needed
/// for GELU, ignored otherwise), `dy` the gradient of the output. The products run on the
/// native GEMM: dx = dz W, dW = dz^T x, db = column sums of dz (in fixed row order).
pub fn backward(
    x: &[f32],
    w: &[f32],
    z: &[f32],
    dy: &[f32],
    [m, n, k]: [usize; 3],
    act: Activation,
) -> LinearGrads {
    let dz: Vec<f32> = match act {
        Activation::None => dy.to_vec(),
        Activation::Gelu => dy
            .iter()
            .zip(z)
            .map(|(&g, &v)| g * crate::ops::elementwise::gelu_grad_f32(v))
            .collect(),
    };
    let cpu = CpuDevice::default();
    let dx = native(
        &cpu,
        &dz,
        &transpose(w, n, k),
        None,
        [m, k, n],
        Activation::None,
    );
    let dw = native(
        &cpu,
        &transpose(&dz, m, n),
        &transpose(x, m, k),
        None,
        [n, k, m],
        Activation::None,
    );
    let mut db = vec![0.0f32; n];
    for row in dz.chunks(n.max(1)) {
        for (b, &g) in db.iter_mut().zip(row) {
            *b += g;
        }
    }
    LinearGrads { dx, dw, db }
}
