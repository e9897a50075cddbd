//! Linear layer `y = x W^T + b` with an optional fused GELU (`shaders/linear.wgsl`).
//! x `[m, k]`, W `[n, k]` (PyTorch's layout), b `[n]`, y `[m, n]`.

use super::{with_last, Activation};
use crate::backend::tensor::Tensor;
use crate::backend::{check_binding, device_range, device_rows, host};
use crate::backend::{CpuDevice, Device};
use crate::error::shape_err;
use crate::error::Result;
use crate::gpu::{Access, GpuContext, Kernel};
use crate::ops::gemm::{self, gemm, Epilogue, Isa, PackedWeight, Rows};
use crate::shaders;
use rayon::prelude::*;

/// What a linear layer is fused with: the native backend does it in the GEMM's packing and
/// epilogue, wgpu runs the LayerNorm and the add as their own kernels.
#[derive(Clone, Copy, Default)]
pub struct Fused<'a> {
    /// LayerNorm of x first: gamma `[k]`, beta `[k]`, eps.
    pub norm: Option<(&'a Tensor, &'a Tensor, f32)>,
    /// Added after the activation; y's shape.
    pub residual: Option<&'a Tensor>,
}

pub(crate) fn run(
    dev: &Device,
    x: &Tensor,
    w: &Tensor,
    b: Option<&Tensor>,
    act: Activation,
    fused: Fused,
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
    if let Some((gamma, beta, _)) = fused.norm {
        if gamma.shape() != [k] || beta.shape() != [k] {
            return Err(shape_err!(
                "linear",
                "norm gamma {:?} and beta {:?} should be [{k}]",
                gamma.shape(),
                beta.shape()
            ));
        }
    }
    if let Some(r) = fused.residual {
        if r.shape() != shape {
            return Err(shape_err!(
                "linear",
                "residual {:?} should be the output's {shape:?}",
                r.shape()
            ));
        }
    }
    match dev {
        Device::Cpu(cpu) => {
            let y = native(cpu, x, w, b, act, fused, [m, n, k])?;
            Ok(cpu.tensor(shape, y))
        }
        Device::Gpu(ctx) => {
            let normed = match fused.norm {
                Some((gamma, beta, eps)) => Some(dev.layer_norm(x, gamma, beta, eps)?),
                None => None,
            };
            let y = gpu(
                ctx,
                normed.as_ref().unwrap_or(x),
                w,
                b,
                [m, n, k],
                act,
                shape,
            )?;
            match fused.residual {
                Some(r) => dev.add(&y, r),
                None => Ok(y),
            }
        }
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
// Native twin: the GEMM of `gemm.rs`, with the weight packed once and kept on its tensor.

fn native(
    cpu: &CpuDevice,
    x: &Tensor,
    w: &Tensor,
    b: Option<&Tensor>,
    act: Activation,
    fused: Fused,
    [m, n, k]: [usize; 3],
) -> Result<Vec<f32>> {
    let xs = host("linear", x)?;
    let rows = match fused.norm {
        Some((gamma, beta, eps)) => Rows::Normed {
            x: xs,
            gamma: host("linear", gamma)?,
            beta: host("linear", beta)?,
            eps,
        },
        None => Rows::Plain(xs),
    };
    let epi = Epilogue {
        bias: b.map(|b| host("linear", b)).transpose()?,
        gelu: act == Activation::Gelu,
        residual: fused.residual.map(|r| host("linear", r)).transpose()?,
    };
    let mut y = cpu.alloc::<f32>(m * n);
    gemm(cpu, rows, m, &*packed(w, n, k)?, epi, &mut y);
    Ok(y)
}

/// A weight's packing: kept on the tensor, or made for this call.
enum Packing<'a> {
    Kept(&'a PackedWeight),
    Fresh(PackedWeight),
}

impl std::ops::Deref for Packing<'_> {
    type Target = PackedWeight;
    fn deref(&self) -> &PackedWeight {
        match self {
            Packing::Kept(p) => p,
            Packing::Fresh(p) => p,
        }
    }
}

/// W `[n, k]` packed for the GEMM. A tensor that owns its storage (a weight) keeps its packing
/// for every later call. The packing runs outside the cell (it is parallel, and a thread
/// waiting inside an initialiser could pick up another call's wait on the same cell); a
/// reshaped view of the same storage packs afresh.
fn packed(w: &Tensor, n: usize, k: usize) -> Result<Packing<'_>> {
    let ws = host("linear", w)?;
    let pack = || PackedWeight::new(ws, n, k, Isa::detect());
    let fits = |p: &&PackedWeight| p.n() == n && p.k() == k;
    let kept = w.owned_host().and_then(|v| {
        if v.derived.get().is_none() {
            let _ = v.derived.set(Box::new(pack()));
        }
        v.derived.get()?.downcast_ref::<PackedWeight>().filter(fits)
    });
    Ok(match kept {
        Some(p) => Packing::Kept(p),
        None => Packing::Fresh(pack()),
    })
}

/// [`Device::feed_forward`]: two fused linear layers, or on the native backend with rows
/// enough for every thread to take [`gemm::FF_TASKS_PER_THREAD`] tasks,
/// [`gemm::feed_forward`]'s row tasks (the same bits).
pub(crate) fn feed_forward(
    dev: &Device,
    x: &Tensor,
    (gamma, beta, eps): (&Tensor, &Tensor, f32),
    (w1, b1): (&Tensor, &Tensor),
    (w2, b2): (&Tensor, &Tensor),
) -> Result<Tensor> {
    let (m, d) = (x.rows(), x.last_dim());
    let h = w1.shape().first().copied().unwrap_or(0);
    let expected = [
        ("first weight", w1, vec![h, d]),
        ("first bias", b1, vec![h]),
        ("second weight", w2, vec![d, h]),
        ("second bias", b2, vec![d]),
        ("norm gamma", gamma, vec![d]),
        ("norm beta", beta, vec![d]),
    ];
    for (what, t, shape) in expected {
        if t.shape() != shape {
            return Err(shape_err!(
                "feed_forward",
                "{what} {:?} should be {shape:?} for input {:?}",
                t.shape(),
                x.shape()
            ));
        }
    }
    let tasks = m.div_ceil(gemm::FF_ROWS);
    match dev {
        Device::Cpu(cpu) if tasks >= gemm::FF_TASKS_PER_THREAD * rayon::current_num_threads() => {
            let (xs, norm) = (
                host("feed_forward", x)?,
                (
                    host("feed_forward", gamma)?,
                    host("feed_forward", beta)?,
                    eps,
                ),
            );
            let mut y = cpu.alloc::<f32>(m * d);
            gemm::feed_forward(
                xs,
                m,
                norm,
                (&*packed(w1, h, d)?, host("feed_forward", b1)?),
                (&*packed(w2, d, h)?, host("feed_forward", b2)?),
                &mut y,
            );
            Ok(cpu.tensor(x.shape().to_vec(), y))
        }
        _ => {
            let norm = Fused {
                norm: Some((gamma, beta, eps)),
                residual: None,
            };
            let f = run(dev, x, w1, Some(b1), Activation::Gelu, norm)?;
            let plus = Fused {
                norm: None,
                residual: Some(x),
            };
            run(dev, &f, w2, Some(b2), Activation::None, plus)
        }
    }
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

/// Backward of [`Device::linear`] on host data: `z` is the pre-activation x W^T + b (needed
/// for GELU, ignored otherwise), `dy` the gradient of the output. The products run on the
/// native GEMM without transposing anything: dx = dz W, dW = dz^T x, db = column sums of dz (in
/// fixed row order).
pub fn backward(
    x: &[f32],
    w: &[f32],
    z: &[f32],
    dy: &[f32],
    [m, n, k]: [usize; 3],
    act: Activation,
) -> LinearGrads {
    let gelu_dz;
    let dz: &[f32] = match act {
        Activation::None => dy,
        Activation::Gelu => {
            gelu_dz = crate::ops::elementwise::gelu_backward(dy, z);
            &gelu_dz
        }
    };
    let cpu = CpuDevice::default();
    let isa = Isa::detect();
    let mut dx = vec![0.0f32; m * k];
    let w_cols = PackedWeight::from_columns(w, k, n, isa);
    gemm(
        &cpu,
        Rows::Plain(dz),
        m,
        &w_cols,
        Epilogue::default(),
        &mut dx,
    );
    let mut dw = vec![0.0f32; n * k];
    let x_cols = PackedWeight::from_columns(x, k, m, isa);
    gemm(
        &cpu,
        Rows::Columns(dz),
        n,
        &x_cols,
        Epilogue::default(),
        &mut dw,
    );
    // Column sums, each column over the rows in order (columns split across threads).
    let mut db = vec![0.0f32; n];
    db.par_chunks_mut(64).enumerate().for_each(|(c, db)| {
        for row in dz.chunks(n.max(1)) {
            for (b, &g) in db.iter_mut().zip(&row[c * 64..]) {
                *b += g;
            }
        }
    });
    LinearGrads { dx, dw, db }
}
