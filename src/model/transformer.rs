//! eps_theta (SPEC section 6), written once against [`Device`]: token encoder MLP, type and step
//! embeddings, L pre-norm encoder layers (PyTorch's `TransformerEncoderLayer` with
//! `norm_first=True`, GELU, dropout 0) with key-padding masks, final norm, and the decoder on the
//! query tokens.

use super::config::{Decoder, ModelConfig};
use super::net::{Linear, Mlp, Net};
use super::pairs;
use super::pointer::{pointer, PointerDims};
use super::weights::Param;
use super::weights::Weights;
use crate::backend::tensor::Tensor;
use crate::backend::Device;
use crate::bridge::{Schedule, STATE};
use crate::error::{shape_err, Error, Result};
use crate::ops::Activation;
use crate::tokens::{anchors, assemble};
use crate::tokens::{TokenBatch, TOKEN};

/// The sinusoidal embedding of integer steps, `[T, d]`, in f64 on the host: for k < d/2,
/// f_k = exp(-ln(10000) k / (d/2)), row t = [sin(t f_k) for all k, cos(t f_k) for all k].
pub fn step_embedding(timesteps: usize, d: usize) -> Vec<f32> {
    let half = d / 2;
    let mut table = vec![0.0f32; timesteps * d];
    for t in 0..timesteps {
        for k in 0..half {
            let f = (-(10000f64.ln()) * k as f64 / half as f64).exp();
            table[t * d + k] = (t as f64 * f).sin() as f32;
            table[t * d + half + k] = (t as f64 * f).cos() as f32;
        }
    }
    table
}

/// The model's tensors on a device.
pub struct Transformer {
    pub config: ModelConfig,
    net: Net<Tensor>,
    /// The pointer decoder's query and stay projections as one `[d + 1, d]` layer (they read
    /// the same input).
    query_stay: Option<Linear<Tensor>>,
    /// `[T, d]`.
    steps: Tensor,
    /// The type embedding `[2, d]` on the host, for building layouts.
    types: Vec<f32>,
    schedule: Schedule,
    /// The pair MLP on the host (`model::pairs`): the bias is built once per batch.
    pair: Option<Mlp<Param>>,
}

/// A token batch as the model sees it, each episode repeated over `chains` chains: built once
/// per batch, reused every step.
pub struct Scenes {
    pub episodes: usize,
    pub chains: usize,
    pub queries: usize,
    pub contexts: usize,
    /// `[E, Nq, 24]` and `[E, Nc, 24]`, as in the batch.
    query: Tensor,
    context: Tensor,
    /// `[E, N, 24]` (N = Nq + Nc): slots 0..10 of query tokens hold x_T, slots 10.. the token
    /// mask applied (the pointer decoder's anchors).
    anchors: Tensor,
    /// `[E*C, N]`, 1 = real token.
    mask: Tensor<u32>,
    /// `[1, N*d]`: type embedding row 0 for query tokens, row 1 for context tokens.
    types: Tensor,
    /// `[E*C*Nq]`: the row of each query token in `[E*C*N]`, u32::MAX if padded.
    query_rows: Tensor<u32>,
    /// `[E*C*Nc]`: the row of each context token in `[E*C*N]`, u32::MAX if padded.
    context_rows: Tensor<u32>,
    /// `[R]`: the rows in `[E*C*N]` of the R real query tokens, in order. The regression
    /// decoder reads nothing else, so the last layer goes on past attention with these rows
    /// alone.
    real_queries: Tensor<u32>,
    /// `[E*C*Nq]`: each query slot's place among the R real queries, u32::MAX if padded (a
    /// gather puts the R outputs back with zeros in the padding, and no read-back on a GPU,
    /// which a scatter's index check needs).
    real_query_of_slot: Tensor<u32>,
    /// With the pair bias, each layer's attention bias `[E, heads, N, N]` (the pointer's
    /// follows the anchors).
    attention_bias: Vec<Tensor>,
}

impl Scenes {
    pub fn scenes(&self) -> usize {
        self.episodes * self.chains
    }
}

impl Transformer {
    /// Uploads the weights to `dev`.
    pub fn new(dev: &Device, weights: &Weights) -> Result<Self> {
        let config = weights.config.clone();
        config.validate()?;
        let mut host = weights.net();
        // The token standardisation folded into the encoder's first layer: W' = W diag(k),
        // b' = b - W' shift.
        let folded = config.standardise.as_ref().map(|a| {
            let l = &host.encoder.hidden;
            let (out, inp) = (l.weight.shape[0], l.weight.shape[1]);
            let mut weight = l.weight.clone();
            let mut bias = l.bias.clone();
            for o in 0..out {
                let row = &mut weight.data[o * inp..][..inp];
                for (w, k) in row.iter_mut().zip(&a.scale) {
                    *w *= k;
                }
                bias.data[o] -= row.iter().zip(&a.shift).map(|(w, s)| w * s).sum::<f32>();
            }
            (weight, bias)
        });
        if let Some((weight, bias)) = &folded {
            host.encoder.hidden = Linear { weight, bias };
        }
        let mut uploaded = host
            .params()
            .into_iter()
            .map(|p| dev.upload(&p.data, &p.shape))
            .collect::<Result<Vec<_>>>()?
            .into_iter();
        let net = host.map(&mut |_| uploaded.next().expect("one tensor per parameter"));
        let query_stay = match &host.pointer {
            None => None,
            Some(head) => {
                let cat = |a: &[f32], b: &[f32]| [a, b].concat();
                let d = config.d;
                Some(Linear {
                    weight: dev.upload(
                        &cat(&head.query.weight.data, &head.stay.weight.data),
                        &[d + 1, d],
                    )?,
                    bias: dev
                        .upload(&cat(&head.query.bias.data, &head.stay.bias.data), &[d + 1])?,
                })
            }
        };
        let t = config.schedule.timesteps;
        let steps = dev.upload(&step_embedding(t, config.d), &[t, config.d])?;
        let pair = host
            .pair
            .as_ref()
            .map(|m| m.map(&mut |p: &&Param| (*p).clone()));
        Ok(Self {
            pair,
            schedule: Schedule::new(config.schedule)?,
            types: host.types.data.clone(),
            config,
            net,
            query_stay,
            steps,
        })
    }

    /// The token encoder on `[n, 24]` tokens as the network sees them (the config's token mask
    /// applied): `[n, d]`, the embedding the Kuhn-Munkres baseline matches.
    pub fn encode(&self, dev: &Device, tokens: &[f32]) -> Result<Tensor> {
        let keep = &self.config.token_mask;
        let masked: Vec<f32> = tokens
            .chunks(TOKEN)
            .flat_map(|tok| {
                tok.iter()
                    .zip(keep)
                    .map(|(&v, &k)| if k != 0 { v } else { 0.0 })
            })
            .collect();
        let x = dev.upload(&masked, &[tokens.len() / TOKEN, TOKEN])?;
        self.net.encoder.forward(dev, &x)
    }

    /// The batch's episodes, each repeated over `chains` chains, on `dev`.
    pub fn scenes(&self, dev: &Device, batch: &TokenBatch, chains: usize) -> Result<Scenes> {
        let (episodes, nq, nc) = (batch.episodes, batch.query_tokens, batch.context_tokens);
        if episodes == 0 || chains == 0 {
            return Err(shape_err!("scenes", "no episodes or no chains"));
        }
        let (n, d, scenes) = (nq + nc, self.config.d, episodes * chains);
        let mut mask = Vec::with_capacity(scenes * n);
        let (mut query_rows, mut context_rows) = (Vec::new(), Vec::new());
        let (mut real_queries, mut real_query_of_slot) = (Vec::new(), Vec::new());
        let row = |real: u8, r: usize| if real != 0 { r as u32 } else { u32::MAX };
        for s in 0..scenes {
            let e = s / chains;
            let (q, c) = (
                &batch.query_mask[e * nq..][..nq],
                &batch.context_mask[e * nc..][..nc],
            );
            mask.extend(q.iter().chain(c).map(|&m| m as u32));
            for (k, &real) in q.iter().enumerate() {
                query_rows.push(row(real, s * n + k));
                real_query_of_slot.push(row(real, real_queries.len()));
                if real != 0 {
                    real_queries.push((s * n + k) as u32);
                }
            }
            for (j, &real) in c.iter().enumerate() {
                context_rows.push(row(real, s * n + nq + j));
            }
        }
        let types: Vec<f32> = (0..n)
            .flat_map(|k| self.types[(k >= nq) as usize * d..][..d].to_vec())
            .collect();
        let mut anchors = anchors(
            &self.config.token_mask,
            &batch.query,
            &batch.context,
            [episodes, nq, nc],
        );
        let mut attention_bias = Vec::new();
        if let (Some(mlp), Some(pb)) = (&self.pair, &self.config.pair_bias) {
            let s_p = batch
                .meta
                .as_ref()
                .map_or(self.config.position_scale, |m| m.position_scale);
            let raw = pairs::pair_mlp(
                &mlp.map(&mut |p| p),
                &pb.features,
                &pairs::batch_comparisons(batch, s_p),
            )
            .raw;
            let (heads, dims) = (self.config.heads, [episodes, nq, nc]);
            for l in 0..self.config.layers {
                let bias = pairs::attention_bias(&raw, dims, heads, l);
                attention_bias.push(dev.upload(&bias, &[episodes, heads, n, n])?);
            }
            anchors.extend(pairs::pointer_bias(&raw, self.config.layers * heads + 1));
        }
        Ok(Scenes {
            episodes,
            chains,
            queries: nq,
            contexts: nc,
            query: dev.upload(&batch.query, &[episodes, nq, TOKEN])?,
            context: dev.upload(&batch.context, &[episodes, nc, TOKEN])?,
            anchors: dev.upload(&anchors, &[anchors.len()])?,
            attention_bias,
            mask: dev.upload(&mask, &[scenes, n])?,
            types: dev.upload(&types, &[1, n * d])?,
            query_rows: dev.upload(&query_rows, &[scenes * nq])?,
            context_rows: dev.upload(&context_rows, &[scenes * nc])?,
            real_queries: dev.upload(&real_queries, &[real_queries.len()])?,
            real_query_of_slot: dev.upload(&real_query_of_slot, &[scenes * nq])?,
        })
    }

    /// The network output `[E, C, Nq, 10]` (in the config's objective's form) for the chains'
    /// states x_t `[E, C, Nq, 10]` at integer step t, and for the pointer decoder the
    /// assignment probabilities `[E*C*Nq, Nc+1]` (last column: stay). Padded queries give zeros.
    pub fn forward(
        &self,
        dev: &Device,
        scenes: &Scenes,
        x_t: &Tensor,
        t: usize,
    ) -> Result<(Tensor, Option<Tensor>)> {
        let (s_n, nq, nc) = (scenes.scenes(), scenes.queries, scenes.contexts);
        let n = nq + nc;
        let d = self.config.d;
        if x_t.shape() != [scenes.episodes, scenes.chains, nq, STATE] {
            return Err(shape_err!(
                "forward",
                "states {:?} do not match the scenes [{}, {}, {nq}, {STATE}]",
                x_t.shape(),
                scenes.episodes,
                scenes.chains
            ));
        }
        if t >= self.config.schedule.timesteps {
            return Err(Error::InvalidConfig(format!(
                "step {t} outside the schedule's 0..{}",
                self.config.schedule.timesteps
            )));
        }
        let tokens = assemble(
            dev,
            x_t,
            &scenes.query,
            &scenes.context,
            self.config.slot_bits(),
        )?;
        // Token encoder, then type and step embeddings.
        let net = &self.net;
        let h = net.encoder.forward(dev, &tokens)?;
        let h = dev.add_row(&h.reshape(&[s_n, n * d]).expect("len"), &scenes.types, 0)?;
        let mut x = dev.add_row(&h.reshape(&[s_n, n, d]).expect("len"), &self.steps, t)?;
        let shape = [scenes.episodes, scenes.chains, nq, STATE];
        let (layers, heads) = (net.layers.len(), self.config.heads);
        match self.config.decoder {
            Decoder::Regress => {
                if scenes.real_queries.is_empty() {
                    return Ok((
                        dev.upload(&vec![0.0; shape.iter().product()], &shape)?,
                        None,
                    ));
                }
                // The decoder reads the real query tokens alone, so past the last attention
                // only their rows are computed.
                for (i, layer) in net.layers.iter().enumerate() {
                    let keep = (i + 1 == layers).then_some(&scenes.real_queries);
                    x = layer.forward(dev, &x, &scenes.mask, heads, keep, None)?;
                }
                if layers == 0 {
                    let flat = x.reshape(&[s_n * n, d]).expect("len");
                    x = dev.gather_rows(&flat, &scenes.real_queries)?;
                }
                let hq = net.final_norm.forward(dev, &x)?;
                let y = net.decoder.forward(dev, &hq)?;
                let y = dev.gather_rows(&y, &scenes.real_query_of_slot)?;
                Ok((y.reshape(&shape).expect("len"), None))
            }
            Decoder::Pointer => {
                for (l, layer) in net.layers.iter().enumerate() {
                    let bias = scenes.attention_bias.get(l);
                    x = layer.forward(dev, &x, &scenes.mask, heads, None, bias)?;
                }
                let x = net.final_norm.forward(dev, &x)?;
                let flat = x.reshape(&[s_n * n, d]).expect("len");
                let hq = dev.gather_rows(&flat, &scenes.query_rows)?;
                let y = net.decoder.forward(dev, &hq)?;
                let (Some(query_stay), Some(head)) = (&self.query_stay, &net.pointer) else {
                    unreachable!("a pointer config has its head (checked at load)");
                };
                let hc = dev.gather_rows(&flat, &scenes.context_rows)?;
                let qs = query_stay.forward(dev, &hq, Activation::None)?;
                let kp = head.key.forward(dev, &hc, Activation::None)?;
                let dims = PointerDims {
                    scenes: s_n,
                    chains: scenes.chains,
                    queries: nq,
                    contexts: nc,
                    d,
                    objective: self.config.objective.output_coefficients(&self.schedule, t),
                };
                let (out, p) = pointer(
                    dev,
                    dims,
                    [&qs, &kp, &y, x_t, &scenes.anchors],
                    &scenes.mask,
                    self.pair.is_some(),
                )?;
                Ok((out.reshape(&shape).expect("len"), Some(p)))
            }
        }
    }
}
