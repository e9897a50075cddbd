//! LayerNorm over the last axis (`shaders/norm.wgsl`), PyTorch's `nn.LayerNorm` with biased
//! variance. x `[rows, d]`, gamma and beta `[d]`.

use crate::backend::tensor::Tensor;
use crate::backend::Device;
use crate::backend::{device_range, device_rows, host};
use crate::error::shape_err;
use crate::error::Result;
use crate::gpu::{Access, Kernel};
use crate::ops::gemm::norm_stats;
use crate::shaders;
use rayon::prelude::*;

static LAYER_NORM: Kernel = Kernel {
    shader: &shaders::NORM,
    entry: "layer_norm",
    bindings: &[Access::Read, Access::Read, Access::Read, Access::ReadWrite],
};

#[repr(C)]
#[derive(Clone, Copy, bytemuck::Pod, bytemuck::Zeroable)]
struct Params {
    rows: u32,
    d: u32,
    eps: f32,
    _pad: u32,
}

pub(crate) fn run(
    dev: &Device,
    x: &Tensor,
    gamma: &Tensor,
    beta: &Tensor,
    eps: f32,
) -> Result<Tensor> {
    let (rows, d) = (x.rows(), x.last_dim());
    if gamma.shape() != [d] || beta.shape() != [d] {
        return Err(shape_err!(
            "layer_norm",
            "gamma {:?} and beta {:?} should be [{d}] for input {:?}",
            gamma.shape(),
            beta.shape(),
            x.shape()
        ));
    }
    match dev {
        Device::Cpu(cpu) => {
            let (xv, g, b) = (
                host("layer_norm", x)?,
                host("layer_norm", gamma)?,
                host("layer_norm", beta)?,
            );
            let mut y = cpu.alloc::<f32>(rows * d);
            if d > 0 {
                y.par_chunks_mut(d).enumerate().for_each(|(r, yr)| {
                    let xr = &xv[r * d..][..d];
                    // The statistics of the GEMM's fused LayerNorm, so both give the same rows.
                    let (mean, inv) = norm_stats(xr, eps);
                    for c in 0..d {
                        yr[c] = (xr[c] - mean) * inv * g[c] + b[c];
                    }
                });
            }
            Ok(cpu.tensor(x.shape().to_vec(), y))
        }
        Device::Gpu(ctx) => {
            let y = Device::output_gpu(ctx, x.shape());
            let (g, b) = (
                device_range("layer_norm", gamma)?,
                device_range("layer_norm", beta)?,
            );
            let row_bytes = (d * 4) as u64;
            for chunk in ctx.row_chunks(rows, &[row_bytes, row_bytes], usize::MAX) {
                let params = Params {
                    rows: chunk.len() as u32,
                    d: d as u32,
                    eps,
                    _pad: 0,
                };
                let buffers = [
                    device_rows("layer_norm", x, chunk.clone())?,
                    g.clone(),
                    b.clone(),
                    device_rows("layer_norm", &y, chunk.clone())?,
                ];
                ctx.dispatch(&LAYER_NORM, &params, &buffers, ctx.grid(chunk.len() as u32));
            }
            Ok(y)
        }
    }
}

/// f64 reference, two-pass.
pub fn reference(x: &[f32], gamma: &[f32], beta: &[f32], d: usize, eps: f64) -> Vec<f64> {
    let mut y = vec![0.0; x.len()];
    for (xr, yr) in x.chunks(d).zip(y.chunks_mut(d)) {
        let mean = xr.iter().map(|&v| v as f64).sum::<f64>() / d as f64;
        let var = xr.iter().map(|&v| (v as f64 - mean).powi(2)).sum::<f64>() / d as f64;
        let inv = 1.0 / (var + eps).sqrt();
        for c in 0..d {
            yr[c] = (xr[c] as f64 - mean) * inv * gamma[c] as f64 + beta[c] as f64;
        }
    }
    y
}

/// Gradients of LayerNorm.
pub struct NormGrads {
    pub dx: Vec<f32>,
    pub dgamma: Vec<f32>,
    pub dbeta: Vec<f32>,
}

/// Rows per partial sum of dgamma and dbeta: fixed, so the sums do not depend on threads.
const GRAD_ROWS: usize = 64;

/// Backward of [`Device::layer_norm`] on host data (statistics recomputed from x):
/// dx = inv (dxhat - mean(dxhat) - xhat mean(dxhat xhat)), dxhat = dy gamma.
pub fn backward(x: &[f32], gamma: &[f32], dy: &[f32], d: usize, eps: f32) -> NormGrads {
    let mut dx = vec![0.0f32; x.len()];
    if d == 0 {
        return NormGrads {
            dx,
            dgamma: vec![],
            dbeta: vec![],
        };
    }
    let partials: Vec<(Vec<f32>, Vec<f32>)> = dx
        .par_chunks_mut(GRAD_ROWS * d)
        .enumerate()
        .map(|(chunk, dxc)| {
            let (mut dg, mut db) = (vec![0.0f32; d], vec![0.0f32; d]);
            for (r, dxr) in dxc.chunks_mut(d).enumerate() {
                let row = chunk * GRAD_ROWS + r;
                let (xr, gr) = (&x[row * d..][..d], &dy[row * d..][..d]);
                let (mean, inv) = norm_stats(xr, eps);
                let (mut m1, mut m2) = (0.0f32, 0.0f32);
                for c in 0..d {
                    let xhat = (xr[c] - mean) * inv;
                    let g = gr[c] * gamma[c];
                    m1 += g;
                    m2 += g * xhat;
                    dg[c] += gr[c] * xhat;
                    db[c] += gr[c];
                }
                let (m1, m2) = (m1 / d as f32, m2 / d as f32);
                for c in 0..d {
                    let xhat = (xr[c] - mean) * inv;
                    dxr[c] = inv * (gr[c] * gamma[c] - m1 - xhat * m2);
                }
            }
            (dg, db)
        })
        .collect();
    let (mut dgamma, mut dbeta) = (vec![0.0f32; d], vec![0.0f32; d]);
    for (dg, db) in partials {
        dgamma.iter_mut().zip(&dg).for_each(|(a, b)| *a += b);
        dbeta.iter_mut().zip(&db).for_each(|(a, b)| *a += b);
    }
    NormGrads { dx, dgamma, dbeta }
}
