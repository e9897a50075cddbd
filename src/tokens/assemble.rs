//! Assembling the transformer's input tokens for every chain (`shaders/tokens.wgsl`): the chain's
//! state x_t in the query tokens' first 10 slots, the rest from the token batch.

use crate::backend::tensor::Tensor;
use crate::backend::Device;
use crate::backend::{device_range, host};
use crate::bridge::STATE;
use crate::error::{shape_err, Result};
use crate::gpu::{Access, Kernel};
use crate::shaders;
use crate::tokens::TOKEN;
use rayon::prelude::*;

static ASSEMBLE: Kernel = Kernel {
    shader: &shaders::TOKENS,
    entry: "assemble",
    bindings: &[Access::Read, Access::Read, Access::Read, Access::ReadWrite],
};

#[repr(C)]
#[derive(Clone, Copy, bytemuck::Pod, bytemuck::Zeroable)]
struct Params {
    episodes: u32,
    chains: u32,
    queries: u32,
    contexts: u32,
    slot_mask: u32,
    _pad: [u32; 3],
}

/// x_t `[E, C, Nq, 10]`, query `[E, Nq, 24]`, context `[E, Nc, 24]` ->
/// tokens `[E*C, Nq+Nc, 24]`, slot s kept where bit s of `slot_mask` is set.
pub fn assemble(
    dev: &Device,
    x_t: &Tensor,
    query: &Tensor,
    context: &Tensor,
    slot_mask: u32,
) -> Result<Tensor> {
    let s = x_t.shape();
    if s.len() != 4 || s[3] != STATE {
        return Err(shape_err!(
            "assemble",
            "states {s:?} should be [E, C, Nq, {STATE}]"
        ));
    }
    let (e_n, c_n, nq) = (s[0], s[1], s[2]);
    let nc = context.shape().get(1).copied().unwrap_or(0);
    if query.shape() != [e_n, nq, TOKEN] || context.shape() != [e_n, nc, TOKEN] {
        return Err(shape_err!(
            "assemble",
            "query {:?} / context {:?} do not match states {s:?}",
            query.shape(),
            context.shape()
        ));
    }
    let n = nq + nc;
    let shape = vec![e_n * c_n, n, TOKEN];
    match dev {
        Device::Cpu(cpu) => {
            let (x, q, c) = (
                host("assemble", x_t)?,
                host("assemble", query)?,
                host("assemble", context)?,
            );
            let mut out = cpu.alloc::<f32>(e_n * c_n * n * TOKEN);
            if n > 0 {
                out.par_chunks_mut(n * TOKEN)
                    .enumerate()
                    .for_each(|(scene, o)| {
                        let e = scene / c_n;
                        for (k, tok) in o.chunks_mut(TOKEN).enumerate() {
                            for (slot, v) in tok.iter_mut().enumerate() {
                                let value = if k < nq {
                                    if slot < STATE {
                                        x[(scene * nq + k) * STATE + slot]
                                    } else {
                                        q[(e * nq + k) * TOKEN + slot]
                                    }
                                } else {
                                    c[(e * nc + k - nq) * TOKEN + slot]
                                };
                                *v = if (slot_mask >> slot) & 1 != 0 {
                                    value
                                } else {
                                    0.0
                                };
                            }
                        }
                    });
            }
            Ok(cpu.tensor(shape, out))
        }
        Device::Gpu(ctx) => {
            let out = Device::output_gpu::<f32>(ctx, &shape);
            let params = Params {
                episodes: e_n as u32,
                chains: c_n as u32,
                queries: nq as u32,
                contexts: nc as u32,
                slot_mask,
                _pad: [0; 3],
            };
            let buffers = [
                device_range("assemble", x_t)?,
                device_range("assemble", query)?,
                device_range("assemble", context)?,
                device_range("assemble", &out)?,
            ];
            if buffers.iter().any(|b| b.size > ctx.max_binding()) {
                return Err(shape_err!(
                    "assemble",
                    "{e_n} episodes x {c_n} chains exceed one storage binding; sample in smaller batches"
                ));
            }
            let groups = ctx.grid((out.len() as u32).div_ceil(256));
            ctx.dispatch(&ASSEMBLE, &params, &buffers, groups);
            Ok(out)
        }
    }
}

/// The pointer decoder's anchors `[B, Nq + Nc, 24]` of `B` episodes' tokens (query
/// `[B, Nq, 24]`, context `[B, Nc, 24]`): a query token's slots 0..10 as they are (x_T), every
/// other slot with the token mask `keep` applied (1 keeps a slot).
pub fn anchors(keep: &[u8], query: &[f32], context: &[f32], [b_n, nq, nc]: [usize; 3]) -> Vec<f32> {
    let mut out = Vec::with_capacity(b_n * (nq + nc) * TOKEN);
    for s in 0..b_n {
        let tokens = query[s * nq * TOKEN..][..nq * TOKEN]
            .chunks(TOKEN)
            .chain(context[s * nc * TOKEN..][..nc * TOKEN].chunks(TOKEN));
        for tok in tokens {
            out.extend(tok.iter().enumerate().map(|(slot, &v)| {
                if slot < STATE || keep[slot] != 0 {
                    v
                } else {
                    0.0
                }
            }));
        }
    }
    out
}
