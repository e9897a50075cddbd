//! eps_theta (SPEC section 6), written once against [`Device`]: token encoder MLP, type and step
//! embeddings, L pre-norm encoder layers (PyTorch's `TransformerEncoderLayer` with
//! `norm_first=True`, GELU, dropout 0) with key-padding masks, final norm, and the decoder on the
//! query tokens.

use super::config::{Decoder, ModelConfig};
use super::pointer::{pointer, PointerDims};
use super::tokens::assemble;
use super::weights::Weights;
use crate::backend::Device;
use crate::bridge::{Schedule, STATE};
use crate::error::{shape_err, Error, Result};
use crate::io::tokens::{TokenBatch, TOKEN};
use crate::ops::Activation;
use crate::tensor::Tensor;
use std::collections::HashMap;

/// LayerNorm epsilon of PyTorch's default.
const LN_EPS: f32 = 1e-5;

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
    params: HashMap<String, Tensor>,
    /// `[T, d]`.
    steps: Tensor,
    /// `type_embedding.weight` `[2, d]` on the host, for building layouts.
    types: Vec<f32>,
    schedule: Schedule,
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
    /// `[E*C*Nq]`: r, or u32::MAX for padded queries (zeroes their outputs).
    real_rows: Tensor<u32>,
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
        let mut params = weights
            .params
            .iter()
            .map(|(name, p)| Ok((name.clone(), dev.upload(&p.data, &p.shape)?)))
            .collect::<Result<HashMap<_, _>>>()?;
        if config.decoder == Decoder::Pointer {
            // pointer.query and pointer.stay read the same input: one [d + 1, d] layer.
            let d = config.d;
            let cat = |a: &str, b: &str| -> Vec<f32> {
                let mut v = weights.get(a).data.clone();
                v.extend_from_slice(&weights.get(b).data);
                v
            };
            params.insert(
                "pointer.query_stay.weight".into(),
                dev.upload(
                    &cat("pointer.query.weight", "pointer.stay.weight"),
                    &[d + 1, d],
                )?,
            );
            params.insert(
                "pointer.query_stay.bias".into(),
                dev.upload(&cat("pointer.query.bias", "pointer.stay.bias"), &[d + 1])?,
            );
        }
        let t = config.schedule.timesteps;
        let steps = dev.upload(&step_embedding(t, config.d), &[t, config.d])?;
        Ok(Self {
            schedule: Schedule::new(config.schedule)?,
            types: weights.get("type_embedding.weight").data.clone(),
            config,
            params,
            steps,
        })
    }

    fn p(&self, name: &str) -> &Tensor {
        &self.params[name]
    }

    fn linear(&self, dev: &Device, x: &Tensor, name: &str, act: Activation) -> Result<Tensor> {
        dev.linear(
            x,
            self.p(&format!("{name}.weight")),
            Some(self.p(&format!("{name}.bias"))),
            act,
        )
    }

    fn norm(&self, dev: &Device, x: &Tensor, name: &str) -> Result<Tensor> {
        dev.layer_norm(
            x,
            self.p(&format!("{name}.weight")),
            self.p(&format!("{name}.bias")),
            LN_EPS,
        )
    }

    /// The batch's episodes, each repeated over `chains` chains, on `dev`.
    pub fn scenes(&self, dev: &Device, batch: &TokenBatch, chains: usize) -> Result<Scenes> {
        let (episodes, nq, nc) = (batch.episodes, batch.query_tokens, batch.context_tokens);
        if episodes == 0 || chains == 0 {
            return Err(shape_err!("scenes", "no episodes or no chains"));
        }
        let (n, d, scenes) = (nq + nc, self.config.d, episodes * chains);
        let mut mask = Vec::with_capacity(scenes * n);
        let (mut query_rows, mut context_rows, mut real_rows) =
            (Vec::new(), Vec::new(), Vec::new());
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
                real_rows.push(row(real, s * nq + k));
            }
            for (j, &real) in c.iter().enumerate() {
                context_rows.push(row(real, s * n + nq + j));
            }
        }
        let types: Vec<f32> = (0..n)
            .flat_map(|k| self.types[(k >= nq) as usize * d..][..d].to_vec())
            .collect();
        let keep = &self.config.token_mask;
        let mut anchors = Vec::with_capacity(episodes * n * TOKEN);
        for e in 0..episodes {
            let tokens = batch.query[e * nq * TOKEN..][..nq * TOKEN]
                .chunks(TOKEN)
                .chain(batch.context[e * nc * TOKEN..][..nc * TOKEN].chunks(TOKEN));
            for tok in tokens {
                anchors.extend(tok.iter().enumerate().map(|(slot, &v)| {
                    if slot < STATE || keep[slot] != 0 {
                        v
                    } else {
                        0.0
                    }
                }));
            }
        }
        Ok(Scenes {
            episodes,
            chains,
            queries: nq,
            contexts: nc,
            query: dev.upload(&batch.query, &[episodes, nq, TOKEN])?,
            context: dev.upload(&batch.context, &[episodes, nc, TOKEN])?,
            anchors: dev.upload(&anchors, &[episodes, n, TOKEN])?,
            mask: dev.upload(&mask, &[scenes, n])?,
            types: dev.upload(&types, &[1, n * d])?,
            query_rows: dev.upload(&query_rows, &[scenes * nq])?,
            context_rows: dev.upload(&context_rows, &[scenes * nc])?,
            real_rows: dev.upload(&real_rows, &[scenes * nq])?,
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
        let h = self.linear(dev, &tokens, "encoder.0", Activation::Gelu)?;
        let h = self.linear(dev, &h, "encoder.2", Activation::None)?;
        let h = dev.add_row(&h.reshape(&[s_n, n * d]).expect("len"), &scenes.types, 0)?;
        let mut x = dev.add_row(&h.reshape(&[s_n, n, d]).expect("len"), &self.steps, t)?;
        for i in 0..self.config.layers {
            let p = format!("layers.{i}");
            let a = self.norm(dev, &x, &format!("{p}.norm1"))?;
            let qkv = dev.linear(
                &a,
                self.p(&format!("{p}.self_attn.in_proj_weight")),
                Some(self.p(&format!("{p}.self_attn.in_proj_bias"))),
                Activation::None,
            )?;
            let att = dev.attention(&qkv, &scenes.mask, self.config.heads)?;
            let o = self.linear(
                dev,
                &att,
                &format!("{p}.self_attn.out_proj"),
                Activation::None,
            )?;
            x = dev.add(&x, &o)?;
            let a = self.norm(dev, &x, &format!("{p}.norm2"))?;
            let f = self.linear(dev, &a, &format!("{p}.linear1"), Activation::Gelu)?;
            let f = self.linear(dev, &f, &format!("{p}.linear2"), Activation::None)?;
            x = dev.add(&x, &f)?;
        }
        let x = self.norm(dev, &x, "final_norm")?;
        // Decoder on the query tokens only.
        let flat = x.reshape(&[s_n * n, d]).expect("len");
        let hq = dev.gather_rows(&flat, &scenes.query_rows)?;
        let y = self.linear(dev, &hq, "decoder.0", Activation::Gelu)?;
        let y = self.linear(dev, &y, "decoder.2", Activation::None)?;
        let shape = [scenes.episodes, scenes.chains, nq, STATE];
        match self.config.decoder {
            Decoder::Regress => {
                let y = dev.gather_rows(&y, &scenes.real_rows)?;
                Ok((y.reshape(&shape).expect("len"), None))
            }
            Decoder::Pointer => {
                let hc = dev.gather_rows(&flat, &scenes.context_rows)?;
                let qs = self.linear(dev, &hq, "pointer.query_stay", Activation::None)?;
                let kp = self.linear(dev, &hc, "pointer.key", Activation::None)?;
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
                )?;
                Ok((out.reshape(&shape).expect("len"), Some(p)))
            }
        }
    }
}
