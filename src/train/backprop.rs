//! Forward pass with a tape and its backward pass for training, on the native backend (SPEC
//! section 6's model; Algorithm 1's loss). The forward uses the same ops as inference, through
//! a cpu [`Device`]; the backward composes the ops' native backward passes. WGSL backward kernels
//! are a later issue: they slot in where `ops::*::backward` are called.

use crate::backend::Device;
use crate::bridge::STATE;
use crate::error::{Error, Result};
use crate::io::tokens::TOKEN;
use crate::model::transformer::step_embedding;
use crate::model::{Decoder, ModelConfig, Weights};
use crate::ops::{attention, elementwise::gelu_f32, linear, norm, rows, Activation};
use std::collections::BTreeMap;

const LN_EPS: f32 = 1e-5;

/// One training batch: B scenes of Nq query and Nc context tokens (queries first), each at its
/// own step t, with the regression target of every query token.
pub struct TrainBatch {
    pub scenes: usize,
    pub queries: usize,
    pub contexts: usize,
    /// `[B, N, 24]` assembled tokens (x_t in the query tokens' first slots, token mask applied).
    pub tokens: Vec<f32>,
    /// `[B, N]` u32, 1 = real.
    pub mask: Vec<u32>,
    /// `[B]`.
    pub t: Vec<usize>,
    /// `[B, Nq, 10]` the objective's target.
    pub target: Vec<f32>,
}

/// Gradients by parameter name.
pub type Grads = BTreeMap<String, Vec<f32>>;

struct Cpu {
    dev: Device,
}

impl Cpu {
    fn linear(&self, w: &Weights, name: &str, x: &[f32], rows: usize, act: Activation) -> Vec<f32> {
        let (wt, bt) = (
            w.get(&format!("{name}.weight")),
            w.get(&format!("{name}.bias")),
        );
        let k = wt.shape[1];
        let x = self.dev.upload(x, &[rows, k]).expect("shape");
        let wd = self.dev.upload(&wt.data, &wt.shape).expect("shape");
        let bd = self.dev.upload(&bt.data, &bt.shape).expect("shape");
        self.dev
            .to_vec(&self.dev.linear(&x, &wd, Some(&bd), act).expect("linear"))
            .expect("host")
    }

    fn norm(&self, w: &Weights, name: &str, x: &[f32], d: usize) -> Vec<f32> {
        let (g, b) = (
            w.get(&format!("{name}.weight")),
            w.get(&format!("{name}.bias")),
        );
        let xt = self.dev.upload(x, &[x.len() / d, d]).expect("shape");
        let (gt, bt) = (
            self.dev.upload(&g.data, &[d]).expect("shape"),
            self.dev.upload(&b.data, &[d]).expect("shape"),
        );
        self.dev
            .to_vec(&self.dev.layer_norm(&xt, &gt, &bt, LN_EPS).expect("norm"))
            .expect("host")
    }

    fn attention(&self, qkv: &[f32], mask: &[u32], dims: attention::Dims) -> Vec<f32> {
        let q = self
            .dev
            .upload(qkv, &[dims.batch, dims.tokens, 3 * dims.d])
            .expect("shape");
        let m = self
            .dev
            .upload(mask, &[dims.batch, dims.tokens])
            .expect("shape");
        self.dev
            .to_vec(&self.dev.attention(&q, &m, dims.heads).expect("attention"))
            .expect("host")
    }
}

/// What the backward pass needs of one encoder layer.
struct LayerTape {
    x_in: Vec<f32>,
    a1: Vec<f32>,
    qkv: Vec<f32>,
    att: Vec<f32>,
    x_mid: Vec<f32>,
    a2: Vec<f32>,
    f1_pre: Vec<f32>,
    f1: Vec<f32>,
}

fn add(a: &mut [f32], b: &[f32]) {
    a.iter_mut().zip(b).for_each(|(x, y)| *x += y);
}

fn acc(grads: &mut Grads, name: &str, g: Vec<f32>) {
    match grads.get_mut(name) {
        Some(v) => add(v, &g),
        None => {
            grads.insert(name.to_string(), g);
        }
    }
}

#[allow(clippy::too_many_arguments)] // the linear layer's operands, named as in its backward
fn lin_back(
    grads: &mut Grads,
    w: &Weights,
    name: &str,
    x: &[f32],
    z: &[f32],
    dy: &[f32],
    rows: usize,
    act: Activation,
) -> Vec<f32> {
    let wt = w.get(&format!("{name}.weight"));
    let (n, k) = (wt.shape[0], wt.shape[1]);
    let g = linear::backward(x, &wt.data, z, dy, [rows, n, k], act);
    acc(grads, &format!("{name}.weight"), g.dw);
    acc(grads, &format!("{name}.bias"), g.db);
    g.dx
}

fn norm_back(
    grads: &mut Grads,
    w: &Weights,
    name: &str,
    x: &[f32],
    dy: &[f32],
    d: usize,
) -> Vec<f32> {
    let g = norm::backward(x, &w.get(&format!("{name}.weight")).data, dy, d, LN_EPS);
    acc(grads, &format!("{name}.weight"), g.dgamma);
    acc(grads, &format!("{name}.bias"), g.dbeta);
    g.dx
}

/// Mean squared error over the real query tokens' 10 slots, and its gradients.
pub fn loss_and_grads(w: &Weights, batch: &TrainBatch) -> Result<(f64, Grads)> {
    let c: &ModelConfig = &w.config;
    if c.decoder != Decoder::Regress {
        return Err(Error::InvalidConfig(
            "training the pointer decoder needs its backward pass, not written yet".into(),
        ));
    }
    let cpu = Cpu { dev: Device::cpu() };
    let (b_n, nq, nc, d) = (batch.scenes, batch.queries, batch.contexts, c.d);
    let n = nq + nc;
    let rows_all = b_n * n;
    // Encoder MLP, then type and per-scene step embeddings.
    let h1_pre = cpu.linear(w, "encoder.0", &batch.tokens, rows_all, Activation::None);
    let h1: Vec<f32> = h1_pre.iter().map(|&v| gelu_f32(v)).collect();
    let mut x = cpu.linear(w, "encoder.2", &h1, rows_all, Activation::None);
    let steps = step_embedding(c.schedule.timesteps, d);
    let types = &w.get("type_embedding.weight").data;
    for s in 0..b_n {
        for k in 0..n {
            let row = &mut x[(s * n + k) * d..][..d];
            add(row, &types[(k >= nq) as usize * d..][..d]);
            add(row, &steps[batch.t[s] * d..][..d]);
        }
    }
    let dims = attention::Dims {
        batch: b_n,
        tokens: n,
        d,
        heads: c.heads,
    };
    let mut tapes = Vec::with_capacity(c.layers);
    for i in 0..c.layers {
        let p = format!("layers.{i}");
        let a1 = cpu.norm(w, &format!("{p}.norm1"), &x, d);
        let qkv = {
            let wt = w.get(&format!("{p}.self_attn.in_proj_weight"));
            let bt = w.get(&format!("{p}.self_attn.in_proj_bias"));
            let xt = cpu.dev.upload(&a1, &[rows_all, d])?;
            let y = cpu.dev.linear(
                &xt,
                &cpu.dev.upload(&wt.data, &wt.shape)?,
                Some(&cpu.dev.upload(&bt.data, &bt.shape)?),
                Activation::None,
            )?;
            cpu.dev.to_vec(&y)?
        };
        let att = cpu.attention(&qkv, &batch.mask, dims);
        let o = cpu.linear(
            w,
            &format!("{p}.self_attn.out_proj"),
            &att,
            rows_all,
            Activation::None,
        );
        let mut x_mid = x.clone();
        add(&mut x_mid, &o);
        let a2 = cpu.norm(w, &format!("{p}.norm2"), &x_mid, d);
        let f1_pre = cpu.linear(w, &format!("{p}.linear1"), &a2, rows_all, Activation::None);
        let f1: Vec<f32> = f1_pre.iter().map(|&v| gelu_f32(v)).collect();
        let f2 = cpu.linear(w, &format!("{p}.linear2"), &f1, rows_all, Activation::None);
        let mut x_out = x_mid.clone();
        add(&mut x_out, &f2);
        tapes.push(LayerTape {
            x_in: std::mem::replace(&mut x, x_out),
            a1,
            qkv,
            att,
            x_mid,
            a2,
            f1_pre,
            f1,
        });
    }
    let xf = cpu.norm(w, "final_norm", &x, d);
    let query_rows: Vec<u32> = (0..b_n)
        .flat_map(|s| (0..nq).map(move |k| (s * n + k) as u32))
        .collect();
    let hq: Vec<f32> = query_rows
        .iter()
        .flat_map(|&r| xf[r as usize * d..][..d].to_vec())
        .collect();
    let q_rows = b_n * nq;
    let dz_pre = cpu.linear(w, "decoder.0", &hq, q_rows, Activation::None);
    let dh: Vec<f32> = dz_pre.iter().map(|&v| gelu_f32(v)).collect();
    let y = cpu.linear(w, "decoder.2", &dh, q_rows, Activation::None);

    // Loss over real query tokens.
    let real: Vec<bool> = (0..q_rows)
        .map(|r| batch.mask[(r / nq) * n + r % nq] != 0)
        .collect();
    let count = real.iter().filter(|&&r| r).count().max(1) * STATE;
    let mut loss = 0.0f64;
    let mut dy = vec![0.0f32; q_rows * STATE];
    for r in (0..q_rows).filter(|&r| real[r]) {
        for s in 0..STATE {
            let e = y[r * STATE + s] - batch.target[r * STATE + s];
            loss += (e as f64) * (e as f64);
            dy[r * STATE + s] = 2.0 * e / count as f32;
        }
    }
    let loss = loss / count as f64;

    // Backward.
    let mut grads = Grads::new();
    let d_dh = lin_back(
        &mut grads,
        w,
        "decoder.2",
        &dh,
        &[],
        &dy,
        q_rows,
        Activation::None,
    );
    let d_hq = lin_back(
        &mut grads,
        w,
        "decoder.0",
        &hq,
        &dz_pre,
        &d_dh,
        q_rows,
        Activation::Gelu,
    );
    let d_xf = rows::gather_backward(&d_hq, &query_rows, rows_all, d);
    let mut dx = norm_back(&mut grads, w, "final_norm", &x, &d_xf, d);
    for (i, tape) in tapes.iter().enumerate().rev() {
        let p = format!("layers.{i}");
        // x_out = x_mid + linear2(gelu(linear1(norm2(x_mid)))).
        let d_f1 = lin_back(
            &mut grads,
            w,
            &format!("{p}.linear2"),
            &tape.f1,
            &[],
            &dx,
            rows_all,
            Activation::None,
        );
        let d_a2 = lin_back(
            &mut grads,
            w,
            &format!("{p}.linear1"),
            &tape.a2,
            &tape.f1_pre,
            &d_f1,
            rows_all,
            Activation::Gelu,
        );
        let mut d_mid = norm_back(&mut grads, w, &format!("{p}.norm2"), &tape.x_mid, &d_a2, d);
        add(&mut d_mid, &dx);
        // x_mid = x_in + out_proj(attention(in_proj(norm1(x_in)))).
        let d_att = lin_back(
            &mut grads,
            w,
            &format!("{p}.self_attn.out_proj"),
            &tape.att,
            &[],
            &d_mid,
            rows_all,
            Activation::None,
        );
        let d_qkv = attention::backward(&tape.qkv, &batch.mask, &d_att, dims);
        let wt = w.get(&format!("{p}.self_attn.in_proj_weight"));
        let g = linear::backward(
            &tape.a1,
            &wt.data,
            &[],
            &d_qkv,
            [rows_all, 3 * d, d],
            Activation::None,
        );
        acc(&mut grads, &format!("{p}.self_attn.in_proj_weight"), g.dw);
        acc(&mut grads, &format!("{p}.self_attn.in_proj_bias"), g.db);
        let mut d_in = norm_back(&mut grads, w, &format!("{p}.norm1"), &tape.x_in, &g.dx, d);
        add(&mut d_in, &d_mid);
        dx = d_in;
    }
    // Embeddings: the type rows collect their tokens' gradients; the step table is fixed.
    let mut d_types = vec![0.0f32; 2 * d];
    for s in 0..b_n {
        for k in 0..n {
            add(
                &mut d_types[(k >= nq) as usize * d..][..d],
                &dx[(s * n + k) * d..][..d],
            );
        }
    }
    acc(&mut grads, "type_embedding.weight", d_types);
    let d_h1 = lin_back(
        &mut grads,
        w,
        "encoder.2",
        &h1,
        &[],
        &dx,
        rows_all,
        Activation::None,
    );
    lin_back(
        &mut grads,
        w,
        "encoder.0",
        &batch.tokens,
        &h1_pre,
        &d_h1,
        rows_all,
        Activation::Gelu,
    );
    Ok((loss, grads))
}

/// The loss alone (validation).
pub fn loss(w: &Weights, batch: &TrainBatch) -> Result<f64> {
    // The forward pass is shared with training; its gradients are dropped.
    loss_and_grads(w, batch).map(|(l, _)| l)
}

/// `[B, N, 24]` tokens from query tokens whose x_t slots hold `x_t` and the context tokens, with
/// the token mask applied.
pub fn assemble_host(
    c: &ModelConfig,
    x_t: &[f32],
    query: &[f32],
    context: &[f32],
    nq: usize,
    nc: usize,
) -> Vec<f32> {
    let b_n = query.len() / (nq * TOKEN).max(1);
    let mut out = Vec::with_capacity(b_n * (nq + nc) * TOKEN);
    for s in 0..b_n {
        for k in 0..nq {
            let tok = &query[(s * nq + k) * TOKEN..][..TOKEN];
            out.extend((0..TOKEN).map(|slot| {
                let v = if slot < STATE {
                    x_t[(s * nq + k) * STATE + slot]
                } else {
                    tok[slot]
                };
                v * c.token_mask[slot] as f32
            }));
        }
        for j in 0..nc {
            let tok = &context[(s * nc + j) * TOKEN..][..TOKEN];
            out.extend(
                tok.iter()
                    .enumerate()
                    .map(|(slot, &v)| v * c.token_mask[slot] as f32),
            );
        }
    }
    out
}
