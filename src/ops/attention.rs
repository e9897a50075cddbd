//! Multi-head self-attention core with a key-padding mask (`shaders/attention.wgsl`).
//!
//! qkv `[batch, tokens, 3d]` is the output of PyTorch's `in_proj` (q | k | v), head h owning
//! columns `h*dh..(h+1)*dh` of each part; mask `[batch, tokens]` u32 (1 = real token).
//! out `[batch, tokens, d]` = per head softmax(q k^T / sqrt(dh)) v over the real keys. Padded
//! queries, and queries of a scene with no real key, get zeros (PyTorch gives NaN there).

use crate::backend::tensor::Tensor;
use crate::backend::Device;
use crate::backend::{device_rows, host};
use crate::error::shape_err;
use crate::error::Result;
use crate::gpu::{Access, Kernel};
use crate::shaders;
use rayon::prelude::*;

static ATTENTION: Kernel = Kernel {
    shader: &shaders::ATTENTION,
    entry: "attention",
    bindings: &[Access::Read, Access::Read, Access::ReadWrite],
};

/// Invocations per workgroup in attention.wgsl.
const THREADS: usize = 64;

#[repr(C)]
#[derive(Clone, Copy, bytemuck::Pod, bytemuck::Zeroable)]
struct Params {
    batch: u32,
    tokens: u32,
    d: u32,
    heads: u32,
    scale: f32,
    _pad: [u32; 3],
}

/// The attention problem's dimensions.
#[derive(Clone, Copy, Debug)]
pub struct Dims {
    pub batch: usize,
    pub tokens: usize,
    pub d: usize,
    pub heads: usize,
}

impl Dims {
    fn head_dim(&self) -> usize {
        self.d / self.heads
    }
}

fn dims(qkv: &Tensor, mask: &Tensor<u32>, heads: usize) -> Result<Dims> {
    let s = qkv.shape();
    if s.len() != 3 || s[2] % 3 != 0 {
        return Err(shape_err!(
            "attention",
            "qkv {s:?} should be [batch, tokens, 3d]"
        ));
    }
    let dims = Dims {
        batch: s[0],
        tokens: s[1],
        d: s[2] / 3,
        heads,
    };
    if heads == 0 || !dims.d.is_multiple_of(heads) {
        return Err(shape_err!(
            "attention",
            "model width {} is not a multiple of {heads} heads",
            dims.d
        ));
    }
    if mask.shape() != [dims.batch, dims.tokens] {
        return Err(shape_err!(
            "attention",
            "mask {:?} should be [{}, {}]",
            mask.shape(),
            dims.batch,
            dims.tokens
        ));
    }
    Ok(dims)
}

pub(crate) fn run(dev: &Device, qkv: &Tensor, mask: &Tensor<u32>, heads: usize) -> Result<Tensor> {
    let dm = dims(qkv, mask, heads)?;
    let Dims {
        batch,
        tokens: n,
        d,
        ..
    } = dm;
    let out_shape = vec![batch, n, d];
    match dev {
        Device::Cpu(cpu) => {
            let (q, m) = (host("attention", qkv)?, host("attention", mask)?);
            let mut out = cpu.alloc::<f32>(batch * n * d);
            if n * d > 0 {
                out.par_chunks_mut(n * d).enumerate().for_each(|(b, o)| {
                    native_scene(dm, &q[b * n * 3 * d..][..n * 3 * d], &m[b * n..][..n], o)
                });
            }
            Ok(cpu.tensor(out_shape, out))
        }
        Device::Gpu(ctx) => {
            let out = Device::output_gpu(ctx, &out_shape);
            // Chunk over scenes: each binding holds whole scenes.
            let (qkv2, mask2, out2) = (
                qkv.reshape(&[batch, n * 3 * d]).expect("same length"),
                mask.reshape(&[batch, n]).expect("same length"),
                out.reshape(&[batch, n * d]).expect("same length"),
            );
            let row_bytes = [(n * 3 * d * 4) as u64, (n * 4) as u64, (n * d * 4) as u64];
            for chunk in ctx.row_chunks(batch, &row_bytes, usize::MAX) {
                let params = Params {
                    batch: chunk.len() as u32,
                    tokens: n as u32,
                    d: d as u32,
                    heads: heads as u32,
                    scale: 1.0 / (dm.head_dim() as f32).sqrt(),
                    _pad: [0; 3],
                };
                let buffers = [
                    device_rows("attention", &qkv2, chunk.clone())?,
                    device_rows("attention", &mask2, chunk.clone())?,
                    device_rows("attention", &out2, chunk.clone())?,
                ];
                let invocations = (chunk.len() * heads * n) as u32;
                let groups = ctx.grid(invocations.div_ceil(THREADS as u32));
                ctx.dispatch(&ATTENTION, &params, &buffers, groups);
            }
            Ok(out)
        }
    }
}

/// One scene on the native backend: qkv `[n, 3d]`, mask `[n]`, out `[n, d]`.
fn native_scene(dm: Dims, qkv: &[f32], mask: &[u32], out: &mut [f32]) {
    let (n, d, dh) = (dm.tokens, dm.d, dm.head_dim());
    let scale = 1.0 / (dh as f32).sqrt();
    let keys: Vec<usize> = (0..n).filter(|&j| mask[j] != 0).collect();
    let mut p = vec![0.0f32; keys.len()];
    for i in 0..n {
        let o = &mut out[i * d..][..d];
        o.fill(0.0);
        if mask[i] == 0 || keys.is_empty() {
            continue;
        }
        for h in 0..dm.heads {
            let q = &qkv[i * 3 * d + h * dh..][..dh];
            let mut max = f32::NEG_INFINITY;
            for (pj, &j) in p.iter_mut().zip(&keys) {
                let k = &qkv[j * 3 * d + d + h * dh..][..dh];
                *pj = q.iter().zip(k).map(|(a, b)| a * b).sum::<f32>() * scale;
                max = max.max(*pj);
            }
            let mut sum = 0.0;
            for pj in p.iter_mut() {
                *pj = (*pj - max).exp();
                sum += *pj;
            }
            let oh = &mut o[h * dh..][..dh];
            for (&pj, &j) in p.iter().zip(&keys) {
                let v = &qkv[j * 3 * d + 2 * d + h * dh..][..dh];
                let w = pj / sum;
                for (oc, &vc) in oh.iter_mut().zip(v) {
                    *oc += w * vc;
                }
            }
        }
    }
}

/// f64 reference of the whole batch.
pub fn reference(qkv: &[f32], mask: &[u32], dm: Dims) -> Vec<f64> {
    let Dims {
        batch,
        tokens: n,
        d,
        heads,
    } = dm;
    let dh = dm.head_dim();
    let scale = 1.0 / (dh as f64).sqrt();
    let at = |b: usize, i: usize, c: usize| qkv[(b * n + i) * 3 * d + c] as f64;
    let mut out = vec![0.0; batch * n * d];
    for b in 0..batch {
        let keys: Vec<usize> = (0..n).filter(|&j| mask[b * n + j] != 0).collect();
        for i in (0..n).filter(|&i| mask[b * n + i] != 0) {
            for h in 0..heads {
                let s: Vec<f64> = keys
                    .iter()
                    .map(|&j| {
                        (0..dh)
                            .map(|c| at(b, i, h * dh + c) * at(b, j, d + h * dh + c))
                            .sum::<f64>()
                            * scale
                    })
                    .collect();
                let max = s.iter().cloned().fold(f64::NEG_INFINITY, f64::max);
                let e: Vec<f64> = s.iter().map(|v| (v - max).exp()).collect();
                let sum: f64 = e.iter().sum();
                for c in 0..dh {
                    out[(b * n + i) * d + h * dh + c] = keys
                        .iter()
                        .zip(&e)
                        .map(|(&j, &w)| w / sum * at(b, j, 2 * d + h * dh + c))
                        .sum();
                }
            }
        }
    }
    out
}

/// Backward of [`Device::attention`] on host data: dqkv `[batch, tokens, 3d]` from dout
/// `[batch, tokens, d]`. Per scene and head, with P recomputed: dV = P^T dO,
/// dS = P (dP - rowsum(dP P)) with dP = dO V^T, dq = dS k scale, dk = dS^T q scale. Padded
/// queries (zero outputs) pass no gradient; padded keys get none.
pub fn backward(qkv: &[f32], mask: &[u32], dout: &[f32], dm: Dims) -> Vec<f32> {
    let (n, d, dh) = (dm.tokens, dm.d, dm.head_dim());
    let scale = 1.0 / (dh as f32).sqrt();
    let mut dqkv = vec![0.0f32; qkv.len()];
    if n * d == 0 {
        return dqkv;
    }
    dqkv.par_chunks_mut(n * 3 * d)
        .enumerate()
        .for_each(|(b, g)| {
            let q = &qkv[b * n * 3 * d..][..n * 3 * d];
            let m = &mask[b * n..][..n];
            let o = &dout[b * n * d..][..n * d];
            let keys: Vec<usize> = (0..n).filter(|&j| m[j] != 0).collect();
            let at = |i: usize, part: usize, h: usize| &q[i * 3 * d + part * d + h * dh..][..dh];
            for h in 0..dm.heads {
                for i in (0..n).filter(|&i| m[i] != 0) {
                    let qi = at(i, 0, h);
                    let s: Vec<f32> = keys
                        .iter()
                        .map(|&j| {
                            qi.iter().zip(at(j, 1, h)).map(|(a, b)| a * b).sum::<f32>() * scale
                        })
                        .collect();
                    let max = s.iter().cloned().fold(f32::NEG_INFINITY, f32::max);
                    let e: Vec<f32> = s.iter().map(|v| (v - max).exp()).collect();
                    let total: f32 = e.iter().sum();
                    let p: Vec<f32> = e.iter().map(|v| v / total).collect();
                    let doi = &o[i * d + h * dh..][..dh];
                    let dp: Vec<f32> = keys
                        .iter()
                        .map(|&j| doi.iter().zip(at(j, 2, h)).map(|(a, b)| a * b).sum::<f32>())
                        .collect();
                    let rowsum: f32 = p.iter().zip(&dp).map(|(a, b)| a * b).sum();
                    for (idx, &j) in keys.iter().enumerate() {
                        let ds = p[idx] * (dp[idx] - rowsum) * scale;
                        // dV_j += p_ij dO_i; dq_i += ds k_j; dk_j += ds q_i.
                        for c in 0..dh {
                            g[j * 3 * d + 2 * d + h * dh + c] += p[idx] * doi[c];
                            g[i * 3 * d + h * dh + c] += ds * at(j, 1, h)[c];
                            g[j * 3 * d + d + h * dh + c] += ds * qi[c];
                        }
                    }
                }
            }
        });
    dqkv
}
