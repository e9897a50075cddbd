//! The pointer decoder's attention over the context anchors (`shaders/pointer.wgsl`) and its
//! native twin; see the shader for the formulas and layouts.

use super::net::POINTER_RESIDUAL;
use crate::backend::tensor::Tensor;
use crate::backend::Device;
use crate::backend::{device_range, host};
use crate::bridge::STATE;
use crate::error::{shape_err, Result};
use crate::gpu::{Access, Kernel};
use crate::shaders;
use crate::tokens::{ANCHOR, TOKEN};
use rayon::prelude::*;

static POINTER: Kernel = Kernel {
    shader: &shaders::POINTER,
    entry: "pointer",
    bindings: &[
        Access::Read,
        Access::Read,
        Access::Read,
        Access::Read,
        Access::Read,
        Access::Read,
        Access::ReadWrite,
        Access::ReadWrite,
    ],
};

#[repr(C)]
#[derive(Clone, Copy, bytemuck::Pod, bytemuck::Zeroable)]
struct Params {
    scenes: u32,
    chains: u32,
    queries: u32,
    contexts: u32,
    d: u32,
    scale: f32,
    alpha: f32,
    beta: f32,
    gamma: f32,
    residual: f32,
    biased: u32,
    _pad: u32,
}

/// The problem's sizes and the objective's output coefficients (alpha, beta, gamma).
#[derive(Clone, Copy, Debug)]
pub struct PointerDims {
    pub scenes: usize,
    pub chains: usize,
    pub queries: usize,
    pub contexts: usize,
    pub d: usize,
    pub objective: [f64; 3],
}

/// Returns (out `[scenes*Nq, 10]`, p `[scenes*Nq, Nc+1]`). `anchors` holds `[episodes, N, 24]`,
/// then with `biased` the pointer bias `[episodes, Nq, Nc + 1]` (see the shader).
pub fn pointer(
    dev: &Device,
    dims: PointerDims,
    [qs, kp, dec, x_t, anchors]: [&Tensor; 5],
    mask: &Tensor<u32>,
    biased: bool,
) -> Result<(Tensor, Tensor)> {
    let PointerDims {
        scenes,
        chains,
        queries: nq,
        contexts: nc,
        d,
        objective: [alpha, beta, gamma],
    } = dims;
    let rows = scenes * nq;
    let n = nq + nc;
    let episodes = scenes / chains.max(1);
    let bias_len = if biased { episodes * nq * (nc + 1) } else { 0 };
    if qs.len() != rows * (d + 1)
        || kp.len() != scenes * nc * d
        || dec.len() != rows * STATE
        || x_t.len() != rows * STATE
        || anchors.len() != episodes * n * TOKEN + bias_len
        || mask.len() != scenes * n
    {
        return Err(shape_err!("pointer", "inputs do not match {dims:?}"));
    }
    let scale = 1.0 / (d as f32).sqrt();
    let width = nc + 1;
    match dev {
        Device::Cpu(cpu) => {
            let (qs, kp, dec, xt, an, m) = (
                host("pointer", qs)?,
                host("pointer", kp)?,
                host("pointer", dec)?,
                host("pointer", x_t)?,
                host("pointer", anchors)?,
                host("pointer", mask)?,
            );
            let mut out = cpu.alloc::<f32>(rows * STATE);
            let mut prob = cpu.alloc::<f32>(rows * width);
            out.par_chunks_mut(STATE)
                .zip(prob.par_chunks_mut(width))
                .enumerate()
                .for_each(|(row, (o, pr))| {
                    let (s, i) = (row / nq, row % nq);
                    let e = s / chains;
                    if m[s * n + i] == 0 {
                        o.fill(0.0);
                        pr.fill(0.0);
                        return;
                    }
                    let q = &qs[row * (d + 1)..][..d + 1];
                    let bias =
                        biased.then(|| &an[episodes * n * TOKEN + (e * nq + i) * width..][..width]);
                    let stay = q[d] + bias.map_or(0.0, |b| b[nc]);
                    let scores: Vec<Option<f32>> = (0..nc)
                        .map(|j| {
                            (m[s * n + nq + j] != 0).then(|| {
                                let k = &kp[(s * nc + j) * d..][..d];
                                let dot = q[..d].iter().zip(k).map(|(a, b)| a * b).sum::<f32>();
                                match bias {
                                    None => dot * scale,
                                    Some(b) => dot.mul_add(scale, b[j]),
                                }
                            })
                        })
                        .collect();
                    let max = scores.iter().flatten().fold(stay, |a, &b| a.max(b));
                    for (pj, sc) in pr.iter_mut().zip(&scores) {
                        *pj = sc.map_or(0.0, |v| (v - max).exp());
                    }
                    pr[nc] = (stay - max).exp();
                    let total: f32 = pr.iter().sum();
                    pr.iter_mut().for_each(|v| *v /= total);
                    let own = (e * n + i) * TOKEN;
                    for c in 0..STATE {
                        let mut x0 =
                            pr[nc] * an[own + ANCHOR + c] + POINTER_RESIDUAL * dec[row * STATE + c];
                        for j in 0..nc {
                            x0 += pr[j] * an[(e * n + nq + j) * TOKEN + ANCHOR + c];
                        }
                        o[c] = (alpha as f32) * xt[row * STATE + c]
                            + (beta as f32) * an[own + c]
                            + (gamma as f32) * x0;
                    }
                });
            Ok((
                cpu.tensor(vec![rows, STATE], out),
                cpu.tensor(vec![rows, width], prob),
            ))
        }
        Device::Gpu(ctx) => {
            let out = Device::output_gpu::<f32>(ctx, &[rows, STATE]);
            let prob = Device::output_gpu::<f32>(ctx, &[rows, width]);
            let params = Params {
                scenes: scenes as u32,
                chains: chains as u32,
                queries: nq as u32,
                contexts: nc as u32,
                d: d as u32,
                scale,
                alpha: alpha as f32,
                beta: beta as f32,
                gamma: gamma as f32,
                residual: POINTER_RESIDUAL,
                biased: biased as u32,
                _pad: 0,
            };
            let buffers = [
                device_range("pointer", qs)?,
                device_range("pointer", kp)?,
                device_range("pointer", dec)?,
                device_range("pointer", x_t)?,
                device_range("pointer", anchors)?,
                device_range("pointer", mask)?,
                device_range("pointer", &out)?,
                device_range("pointer", &prob)?,
            ];
            if buffers.iter().any(|b| b.size > ctx.max_binding()) {
                return Err(shape_err!(
                    "pointer",
                    "{scenes} scenes exceed one storage binding; sample in smaller batches"
                ));
            }
            ctx.dispatch(
                &POINTER,
                &params,
                &buffers,
                ctx.grid((rows as u32).div_ceil(64)),
            );
            Ok((out, prob))
        }
    }
}
