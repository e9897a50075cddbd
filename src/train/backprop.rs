//! Forward pass with a tape and its backward pass for training, on the native backend (SPEC
//! section 6's model; Algorithm 1's loss). The forward uses the same ops as inference, through
//! a cpu [`Device`]; the backward composes the ops' native backward passes. WGSL backward kernels
//! are a later issue: they slot in where `ops::*::backward` are called.

// The pointer and loss loops index several arrays by the same token index.
#![allow(clippy::needless_range_loop)]

use crate::backend::Device;
use crate::bridge::STATE;
use crate::error::Result;
use crate::model::net::{Linear, Net, Norm, PointerHead, LN_EPS, POINTER_RESIDUAL};
use crate::model::pairs::{self, PAIR_FEATURES};
use crate::model::transformer::step_embedding;
use crate::model::weights::Param;
use crate::model::{ModelConfig, Weights};
use crate::ops::{attention, elementwise::gelu_vec, linear, norm, rows, Activation};
use crate::tokens::{ANCHOR, TOKEN};
use rayon::prelude::*;
use std::collections::BTreeMap;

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
    /// `[B, Nq, 10]` the states x_t (unmasked; the pointer decoder's objective conversion).
    pub x_t: Vec<f32>,
    /// `[B, N, 24]`: query tokens' slots 0..10 hold x_T, slots 10.. the token-masked anchors
    /// (the pointer decoder's attention values), as `Transformer::scenes` builds them.
    pub anchors: Vec<f32>,
    /// `[B, Nq]` each query's partner context token (`pair.npy`; -1: it stays).
    pub partner: Vec<i32>,
    /// Weight of the pairing loss: the mean over real queries of -ln p_i(partner) of the
    /// pointer decoder's assignment probabilities (stay when there is no partner), added to
    /// the bridge objective. 0 leaves it out; a decoder without p refuses any other value.
    pub pairing: f32,
    /// With the pair bias, the comparison vectors `[B, Nq, Nc + 1, 13]`
    /// (`model::pairs::comparisons`, unstandardised); else empty.
    pub pairs: Vec<f32>,
}

/// Gradients by parameter name (what the optimiser and its checkpoints key on).
pub type Grads = BTreeMap<String, Vec<f32>>;

/// Gradients as the model's tree, zero to start.
type GradNet = Net<Vec<f32>>;

/// The cpu device the taped forward pass runs its ops on.
struct Host {
    dev: Device,
}

impl Host {
    fn linear(
        &self,
        l: &Linear<&Param>,
        x: &[f32],
        rows: usize,
        act: Activation,
    ) -> Result<Vec<f32>> {
        let k = l.weight.shape[1];
        let up = |p: &Param| self.dev.upload(&p.data, &p.shape);
        let x = self.dev.upload(x, &[rows, k])?;
        let y = self
            .dev
            .linear(&x, &up(l.weight)?, Some(&up(l.bias)?), act)?;
        self.dev.to_vec(&y)
    }

    fn norm(&self, n: &Norm<&Param>, x: &[f32], d: usize) -> Result<Vec<f32>> {
        let xt = self.dev.upload(x, &[x.len() / d, d])?;
        let (g, b) = (
            self.dev.upload(&n.weight.data, &[d])?,
            self.dev.upload(&n.bias.data, &[d])?,
        );
        self.dev.to_vec(&self.dev.layer_norm(&xt, &g, &b, LN_EPS)?)
    }

    fn attention(
        &self,
        qkv: &[f32],
        mask: &[u32],
        dims: attention::Dims,
        bias: Option<&[f32]>,
    ) -> Result<Vec<f32>> {
        let (b, n) = (dims.batch, dims.tokens);
        let q = self.dev.upload(qkv, &[b, n, 3 * dims.d])?;
        let m = self.dev.upload(mask, &[b, n])?;
        let bias = bias
            .map(|v| self.dev.upload(v, &[b, dims.heads, n, n]))
            .transpose()?;
        self.dev
            .to_vec(&self.dev.attention(&q, &m, dims.heads, bias.as_ref())?)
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
    /// The attention bias `[B, heads, N, N]` (with the pair bias; else empty).
    bias: Vec<f32>,
}

fn add(a: &mut [f32], b: &[f32]) {
    // Element-wise: the split across threads changes no result.
    a.par_chunks_mut(1 << 14)
        .zip(b.par_chunks(1 << 14))
        .for_each(|(a, b)| a.iter_mut().zip(b).for_each(|(x, y)| *x += y));
}

impl Linear<&Param> {
    /// Accumulates this layer's weight and bias gradients into `grad` and returns dx, for
    /// y = act(x W^T + b) with pre-activation z (empty without an activation).
    fn backward(
        &self,
        grad: &mut Linear<Vec<f32>>,
        x: &[f32],
        z: &[f32],
        dy: &[f32],
        rows: usize,
        act: Activation,
    ) -> Vec<f32> {
        let (n, k) = (self.weight.shape[0], self.weight.shape[1]);
        let g = linear::backward(x, &self.weight.data, z, dy, [rows, n, k], act);
        add(&mut grad.weight, &g.dw);
        add(&mut grad.bias, &g.db);
        g.dx
    }
}

impl Norm<&Param> {
    fn backward(&self, grad: &mut Norm<Vec<f32>>, x: &[f32], dy: &[f32], d: usize) -> Vec<f32> {
        let g = norm::backward(x, &self.weight.data, dy, d, LN_EPS);
        add(&mut grad.weight, &g.dgamma);
        add(&mut grad.bias, &g.dbeta);
        g.dx
    }
}

/// Mean squared error over the real query tokens' 10 slots, and its gradients.
pub fn loss_and_grads(w: &Weights, batch: &TrainBatch) -> Result<(f64, Grads)> {
    let c: &ModelConfig = &w.config;
    let net = w.net();
    let host = Host { dev: Device::cpu() };
    let (b_n, nq, nc, d) = (batch.scenes, batch.queries, batch.contexts, c.d);
    let n = nq + nc;
    let rows_all = b_n * n;
    // Encoder MLP, then type and per-scene step embeddings.
    // The tokens as the encoder reads them: standardised when the model is.
    let tokens = match &c.standardise {
        None => std::borrow::Cow::Borrowed(&batch.tokens[..]),
        Some(a) => {
            let mut t = batch.tokens.clone();
            a.apply(&mut t);
            std::borrow::Cow::Owned(t)
        }
    };
    // The pair MLP's biases, one set per batch.
    let pair = match (&net.pair, &c.pair_bias) {
        (Some(mlp), Some(pb)) => {
            if batch.pairs.len() != b_n * nq * (nc + 1) * PAIR_FEATURES {
                return Err(crate::Error::InvalidConfig(format!(
                    "the pair bias needs {} comparison values; the batch has {}",
                    b_n * nq * (nc + 1) * PAIR_FEATURES,
                    batch.pairs.len()
                )));
            }
            Some(pairs::pair_mlp(mlp, &pb.features, &batch.pairs))
        }
        _ => None,
    };
    let enc = &net.encoder;
    let h1_pre = host.linear(&enc.hidden, &tokens, rows_all, Activation::None)?;
    let h1 = gelu_vec(&h1_pre);
    let mut x = host.linear(&enc.out, &h1, rows_all, Activation::None)?;
    let steps = step_embedding(c.schedule.timesteps, d);
    let types = &net.types.data;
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
    for (l, layer) in net.layers.iter().enumerate() {
        let bias = pair.as_ref().map_or_else(Vec::new, |po| {
            pairs::attention_bias(&po.raw, [b_n, nq, nc], c.heads, l)
        });
        let a1 = host.norm(&layer.norm1, &x, d)?;
        let qkv = host.linear(&layer.in_proj, &a1, rows_all, Activation::None)?;
        let biased = (!bias.is_empty()).then_some(&bias[..]);
        let att = host.attention(&qkv, &batch.mask, dims, biased)?;
        let o = host.linear(&layer.out_proj, &att, rows_all, Activation::None)?;
        let mut x_mid = x.clone();
        add(&mut x_mid, &o);
        let a2 = host.norm(&layer.norm2, &x_mid, d)?;
        let f1_pre = host.linear(&layer.linear1, &a2, rows_all, Activation::None)?;
        let f1 = gelu_vec(&f1_pre);
        let f2 = host.linear(&layer.linear2, &f1, rows_all, Activation::None)?;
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
            bias,
        });
    }
    let xf = host.norm(&net.final_norm, &x, d)?;
    let query_rows: Vec<u32> = (0..b_n)
        .flat_map(|s| (0..nq).map(move |k| (s * n + k) as u32))
        .collect();
    let hq: Vec<f32> = query_rows
        .iter()
        .flat_map(|&r| xf[r as usize * d..][..d].to_vec())
        .collect();
    let q_rows = b_n * nq;
    let dec = &net.decoder;
    let dz_pre = host.linear(&dec.hidden, &hq, q_rows, Activation::None)?;
    let dh = gelu_vec(&dz_pre);
    let y = host.linear(&dec.out, &dh, q_rows, Activation::None)?;

    let pointer_tape = match &net.pointer {
        None => None,
        Some(head) => {
            let outs = c.layers * c.heads + 1;
            let bias = pair.as_ref().map(|po| pairs::pointer_bias(&po.raw, outs));
            Some(pointer_forward(
                &host,
                c,
                head,
                batch,
                (&xf, &hq, &y),
                bias,
            )?)
        }
    };
    let y = pointer_tape.as_ref().map_or(y, |tp| tp.out.clone());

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
    let mut loss = loss / count as f64;
    // The pairing loss's gradient on the pointer's logits, (p - onehot) w / rows.
    let d_logits = if batch.pairing == 0.0 {
        None
    } else {
        let Some(tp) = &pointer_tape else {
            return Err(crate::Error::InvalidConfig(format!(
                "a pairing loss (weight {}) needs the pointer decoder's assignment probabilities",
                batch.pairing
            )));
        };
        let width = nc + 1;
        if batch.partner.len() != q_rows {
            return Err(crate::Error::InvalidConfig(format!(
                "a pairing loss needs a partner for each of the {q_rows} queries; the batch has {}",
                batch.partner.len()
            )));
        }
        let rows = real.iter().filter(|&&r| r).count().max(1);
        let w = batch.pairing / rows as f32;
        let mut d = vec![0.0f32; q_rows * width];
        let mut ce = 0.0f64;
        for r in (0..q_rows).filter(|&r| real[r]) {
            // -1 stays; `TokenDataset::read` holds every other partner to a real context.
            let label = usize::try_from(batch.partner[r]).map_or(nc, |j| j.min(nc));
            let p = &tp.p[r * width..][..width];
            ce -= (p[label] as f64).max(f64::MIN_POSITIVE).ln();
            let dr = &mut d[r * width..][..width];
            for (dj, &pj) in dr.iter_mut().zip(p) {
                *dj = w * pj;
            }
            dr[label] -= w;
        }
        loss += batch.pairing as f64 * ce / rows as f64;
        Some(d)
    };

    // Backward.
    let mut g: GradNet = net.map(&mut |p| vec![0.0f32; p.data.len()]);
    let (dy, d_hq_pointer, d_hc, d_scores) = match (&pointer_tape, &net.pointer, &mut g.pointer) {
        (Some(tp), Some(head), Some(grad)) => {
            let (ddec, d_hq, d_hc, d_scores) =
                pointer_backward(head, grad, batch, tp, &hq, &dy, d_logits.as_deref());
            (ddec, Some(d_hq), Some(d_hc), Some(d_scores))
        }
        _ => (dy, None, None, None),
    };
    // The pair MLP's output gradients: [B * Nq * (Nc + 1), L h + 1], the pointer's column now,
    // each layer's as its attention backward gives them.
    let outs = c.layers * c.heads + 1;
    let mut d_raw = pair.as_ref().map(|_| {
        let mut d = vec![0.0f32; b_n * nq * (nc + 1) * outs];
        if let Some(ds) = &d_scores {
            for (row, &v) in d.chunks_exact_mut(outs).zip(ds) {
                row[outs - 1] = v;
            }
        }
        d
    });
    let d_dh = dec
        .out
        .backward(&mut g.decoder.out, &dh, &[], &dy, q_rows, Activation::None);
    let mut d_hq = dec.hidden.backward(
        &mut g.decoder.hidden,
        &hq,
        &dz_pre,
        &d_dh,
        q_rows,
        Activation::Gelu,
    );
    if let Some(extra) = d_hq_pointer {
        add(&mut d_hq, &extra);
    }
    let mut d_xf = rows::gather_backward(&d_hq, &query_rows, rows_all, d);
    if let Some(d_hc) = d_hc {
        let context_rows: Vec<u32> = (0..b_n)
            .flat_map(|s| (0..nc).map(move |j| (s * n + nq + j) as u32))
            .collect();
        add(
            &mut d_xf,
            &rows::gather_backward(&d_hc, &context_rows, rows_all, d),
        );
    }
    let mut dx = net.final_norm.backward(&mut g.final_norm, &x, &d_xf, d);
    let layers = net.layers.iter().zip(&mut g.layers).zip(&tapes).enumerate();
    for (l, ((layer, grad), tape)) in layers.rev() {
        // x_out = x_mid + linear2(gelu(linear1(norm2(x_mid)))).
        let none = Activation::None;
        let d_f1 = layer
            .linear2
            .backward(&mut grad.linear2, &tape.f1, &[], &dx, rows_all, none);
        let d_a2 = layer.linear1.backward(
            &mut grad.linear1,
            &tape.a2,
            &tape.f1_pre,
            &d_f1,
            rows_all,
            Activation::Gelu,
        );
        let mut d_mid = layer.norm2.backward(&mut grad.norm2, &tape.x_mid, &d_a2, d);
        add(&mut d_mid, &dx);
        // x_mid = x_in + out_proj(attention(in_proj(norm1(x_in)))).
        let d_att =
            layer
                .out_proj
                .backward(&mut grad.out_proj, &tape.att, &[], &d_mid, rows_all, none);
        let biased = (!tape.bias.is_empty()).then_some(&tape.bias[..]);
        let (d_qkv, d_bias) = attention::backward(&tape.qkv, &batch.mask, &d_att, dims, biased);
        if let (Some(d_raw), Some(db)) = (d_raw.as_mut(), d_bias) {
            pairs::attention_bias_backward(&db, d_raw, [b_n, nq, nc], c.heads, l);
        }
        let d_a1 = layer
            .in_proj
            .backward(&mut grad.in_proj, &tape.a1, &[], &d_qkv, rows_all, none);
        let mut d_in = layer.norm1.backward(&mut grad.norm1, &tape.x_in, &d_a1, d);
        add(&mut d_in, &d_mid);
        dx = d_in;
    }
    // Embeddings: the type rows collect their tokens' gradients; the step table is fixed.
    for s in 0..b_n {
        for k in 0..n {
            add(
                &mut g.types[(k >= nq) as usize * d..][..d],
                &dx[(s * n + k) * d..][..d],
            );
        }
    }
    let d_h1 = enc.out.backward(
        &mut g.encoder.out,
        &h1,
        &[],
        &dx,
        rows_all,
        Activation::None,
    );
    enc.hidden.backward(
        &mut g.encoder.hidden,
        &tokens,
        &h1_pre,
        &d_h1,
        rows_all,
        Activation::Gelu,
    );
    if let (Some(po), Some(d_raw), Some(mlp), Some(grad)) =
        (&pair, &d_raw, &net.pair, g.pair.as_mut())
    {
        let rows = d_raw.len() / outs;
        let none = Activation::None;
        let d_hidden = mlp
            .out
            .backward(&mut grad.out, &po.hidden, &[], d_raw, rows, none);
        mlp.hidden.backward(
            &mut grad.hidden,
            &po.inputs,
            &po.pre,
            &d_hidden,
            rows,
            Activation::Gelu,
        );
    }
    Ok((loss, named(c, g)))
}

/// The gradient tree keyed by the parameters' names.
fn named(c: &ModelConfig, mut g: GradNet) -> Grads {
    let layout = Net::layout(c);
    let mut names = layout.params().into_iter().map(|s| s.name.clone());
    let mut out = Grads::new();
    g.each_mut(&mut |v| {
        out.insert(
            names.next().expect("one name per parameter"),
            std::mem::take(v),
        );
    });
    out
}

/// What the pointer decoder's backward pass needs.
struct PointerTape {
    /// `[B*Nq, 10]` the output in the objective's form.
    out: Vec<f32>,
    /// `[B*Nq, Nc+1]` assignment probabilities (last column: stay).
    p: Vec<f32>,
    /// `[B*Nq, d]`, `[B*Nc, d]`.
    q: Vec<f32>,
    k: Vec<f32>,
    /// `[B*Nc, d]` the context tokens' final-norm outputs.
    hc: Vec<f32>,
    /// Per scene: gamma of out = alpha x_t + beta x_T + gamma x0_hat.
    gamma: Vec<f32>,
}

/// The pointer decoder of SPEC section 6 on the host, with each scene's own step t.
fn pointer_forward(
    host: &Host,
    c: &ModelConfig,
    head: &PointerHead<&Param>,
    b: &TrainBatch,
    (xf, hq, dec): (&[f32], &[f32], &[f32]),
    bias: Option<Vec<f32>>,
) -> Result<PointerTape> {
    let (b_n, nq, nc, d) = (b.scenes, b.queries, b.contexts, c.d);
    let n = nq + nc;
    let schedule = crate::bridge::Schedule::new(c.schedule)?;
    let hc: Vec<f32> = (0..b_n)
        .flat_map(|s| xf[(s * n + nq) * d..(s * n + n) * d].to_vec())
        .collect();
    let q = host.linear(&head.query, hq, b_n * nq, Activation::None)?;
    let stay = host.linear(&head.stay, hq, b_n * nq, Activation::None)?;
    let k = host.linear(&head.key, &hc, b_n * nc, Activation::None)?;
    let scale = 1.0 / (d as f32).sqrt();
    let width = nc + 1;
    let (mut out, mut p) = (
        vec![0.0f32; b_n * nq * STATE],
        vec![0.0f32; b_n * nq * width],
    );
    let mut gamma = Vec::with_capacity(b_n);
    for s in 0..b_n {
        let [alpha, beta, g] = c
            .objective
            .output_coefficients(&schedule, b.t[s])
            .map(|v| v as f32);
        gamma.push(g);
        for i in (0..nq).filter(|&i| b.mask[s * n + i] != 0) {
            let r = s * nq + i;
            let qi = &q[r * d..][..d];
            let pr = &mut p[r * width..][..width];
            let row_bias = bias.as_ref().map(|v| &v[r * width..][..width]);
            let stay_r = stay[r] + row_bias.map_or(0.0, |v| v[nc]);
            let mut max = stay_r;
            for j in 0..nc {
                if b.mask[s * n + nq + j] != 0 {
                    let dot = qi
                        .iter()
                        .zip(&k[(s * nc + j) * d..][..d])
                        .map(|(a, b)| a * b)
                        .sum::<f32>();
                    pr[j] = match row_bias {
                        None => dot * scale,
                        Some(v) => dot.mul_add(scale, v[j]),
                    };
                    max = max.max(pr[j]);
                }
            }
            for j in 0..nc {
                pr[j] = if b.mask[s * n + nq + j] != 0 {
                    (pr[j] - max).exp()
                } else {
                    0.0
                };
            }
            pr[nc] = (stay_r - max).exp();
            let total: f32 = pr.iter().sum();
            pr.iter_mut().for_each(|v| *v /= total);
            let own = &b.anchors[(s * n + i) * TOKEN..][..TOKEN];
            for st in 0..STATE {
                let mut x0 = pr[nc] * own[ANCHOR + st] + POINTER_RESIDUAL * dec[r * STATE + st];
                for j in 0..nc {
                    x0 += pr[j] * b.anchors[(s * n + nq + j) * TOKEN + ANCHOR + st];
                }
                out[r * STATE + st] = alpha * b.x_t[r * STATE + st] + beta * own[st] + g * x0;
            }
        }
    }
    Ok(PointerTape {
        out,
        p,
        q,
        k,
        hc,
        gamma,
    })
}

/// Backward of [`pointer_forward`]: accumulates the pointer layers' gradients and returns the
/// gradient of the MLP decoder's output, of hq and of hc, and of the scores s_ij and the stay
/// score `[B * Nq, Nc + 1]` (the pointer bias's).
fn pointer_backward(
    head: &PointerHead<&Param>,
    grad: &mut PointerHead<Vec<f32>>,
    b: &TrainBatch,
    tp: &PointerTape,
    hq: &[f32],
    dout: &[f32],
    d_logits: Option<&[f32]>,
) -> (Vec<f32>, Vec<f32>, Vec<f32>, Vec<f32>) {
    let (b_n, nq, nc, d) = (b.scenes, b.queries, b.contexts, head.key.weight.shape[1]);
    let n = nq + nc;
    let width = nc + 1;
    let scale = 1.0 / (d as f32).sqrt();
    let mut ddec = vec![0.0f32; b_n * nq * STATE];
    let mut dq = vec![0.0f32; b_n * nq * d];
    let mut dstay = vec![0.0f32; b_n * nq];
    let mut dk = vec![0.0f32; b_n * nc * d];
    let mut d_scores = vec![0.0f32; b_n * nq * width];
    for s in 0..b_n {
        for i in (0..nq).filter(|&i| b.mask[s * n + i] != 0) {
            let r = s * nq + i;
            let pr = &tp.p[r * width..][..width];
            let dx0: Vec<f32> = (0..STATE)
                .map(|st| tp.gamma[s] * dout[r * STATE + st])
                .collect();
            for st in 0..STATE {
                ddec[r * STATE + st] = POINTER_RESIDUAL * dx0[st];
            }
            let anchor = |k: usize| &b.anchors[(s * n + k) * TOKEN + ANCHOR..][..STATE];
            let dp: Vec<f32> = (0..width)
                .map(|j| {
                    let a = if j < nc { anchor(nq + j) } else { anchor(i) };
                    a.iter().zip(&dx0).map(|(x, y)| x * y).sum()
                })
                .collect();
            let mean: f32 = pr.iter().zip(&dp).map(|(a, b)| a * b).sum();
            // Gradients on the logits: the output's through the softmax, plus the pairing
            // loss's where there is one.
            let extra = |j: usize| d_logits.map_or(0.0, |d| d[r * width + j]);
            for j in 0..nc {
                let d_score = pr[j] * (dp[j] - mean) + extra(j);
                d_scores[r * width + j] = d_score;
                let ds = d_score * scale;
                if ds != 0.0 {
                    for c in 0..d {
                        dq[r * d + c] += ds * tp.k[(s * nc + j) * d + c];
                        dk[(s * nc + j) * d + c] += ds * tp.q[r * d + c];
                    }
                }
            }
            dstay[r] = pr[nc] * (dp[nc] - mean) + extra(nc);
            d_scores[r * width + nc] = dstay[r];
        }
    }
    let (rows_q, none) = (b_n * nq, Activation::None);
    let mut d_hq = head
        .query
        .backward(&mut grad.query, hq, &[], &dq, rows_q, none);
    let d_stay = head
        .stay
        .backward(&mut grad.stay, hq, &[], &dstay, rows_q, none);
    add(&mut d_hq, &d_stay);
    let d_hc = head
        .key
        .backward(&mut grad.key, &tp.hc, &[], &dk, b_n * nc, none);
    (ddec, d_hq, d_hc, d_scores)
}

/// The loss alone (validation).
pub fn loss(w: &Weights, batch: &TrainBatch) -> Result<f64> {
    // The forward pass is shared with training; its gradients are dropped.
    loss_and_grads(w, batch).map(|(l, _)| l)
}
