//! eps_theta (SPEC section 6), written once against [`Device`]: token encoder MLP, type and step
//! embeddings, L pre-norm encoder layers (PyTorch's `TransformerEncoderLayer` with
//! `norm_first=True`, GELU, dropout 0) with key-padding masks, final norm, and the decoder on the
//! query tokens.

use super::config::{Decoder, ModelConfig};
use super::weights::Weights;
use crate::backend::Device;
use crate::bridge::STATE;
use crate::error::{shape_err, Error, Result};
use crate::io::tokens::TOKEN;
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
}

/// What one batch of scenes looks like to the model: built once per batch, reused every step.
pub struct SceneLayout {
    pub scenes: usize,
    pub queries: usize,
    pub contexts: usize,
    /// `[scenes, N]` (N = queries + contexts), 1 = real token.
    mask: Tensor<u32>,
    /// `[1, N*d]`: type embedding row 0 for query tokens, row 1 for context tokens.
    types: Tensor,
    /// `[scenes * queries]`: the row of each query token in `[scenes * N]`, u32::MAX if padded.
    query_rows: Tensor<u32>,
    /// `[scenes * queries]`: r, or u32::MAX for padded queries (zeroes their outputs).
    real_rows: Tensor<u32>,
}

impl Transformer {
    /// Uploads the weights to `dev`.
    pub fn new(dev: &Device, weights: &Weights) -> Result<Self> {
        let config = weights.config.clone();
        config.validate()?;
        if config.decoder == Decoder::Pointer {
            return Err(Error::InvalidConfig(
                "the pointer decoder is not implemented in this build yet (only `regress`)".into(),
            ));
        }
        let params = weights
            .params
            .iter()
            .map(|(name, p)| Ok((name.clone(), dev.upload(&p.data, &p.shape)?)))
            .collect::<Result<HashMap<_, _>>>()?;
        let t = config.schedule.timesteps;
        let steps = dev.upload(&step_embedding(t, config.d), &[t, config.d])?;
        Ok(Self {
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

    /// The layout of `chains` copies of every episode's scene. Masks `[E, Nq]`, `[E, Nc]`.
    pub fn layout(
        &self,
        dev: &Device,
        query_mask: &[u8],
        context_mask: &[u8],
        episodes: usize,
        chains: usize,
    ) -> Result<SceneLayout> {
        if episodes == 0
            || !query_mask.len().is_multiple_of(episodes)
            || !context_mask.len().is_multiple_of(episodes)
        {
            return Err(shape_err!(
                "layout",
                "masks do not split into {episodes} episodes"
            ));
        }
        let (nq, nc) = (query_mask.len() / episodes, context_mask.len() / episodes);
        let (n, d, scenes) = (nq + nc, self.config.d, episodes * chains);
        let mut mask = Vec::with_capacity(scenes * n);
        let mut query_rows = Vec::with_capacity(scenes * nq);
        let mut real_rows = Vec::with_capacity(scenes * nq);
        for s in 0..scenes {
            let e = s / chains;
            let q = &query_mask[e * nq..][..nq];
            mask.extend(
                q.iter()
                    .chain(&context_mask[e * nc..][..nc])
                    .map(|&m| m as u32),
            );
            for (k, &real) in q.iter().enumerate() {
                query_rows.push(if real != 0 {
                    (s * n + k) as u32
                } else {
                    u32::MAX
                });
                real_rows.push(if real != 0 {
                    (s * nq + k) as u32
                } else {
                    u32::MAX
                });
            }
        }
        let types: Vec<f32> = (0..n)
            .flat_map(|k| self.types[(k >= nq) as usize * d..][..d].to_vec())
            .collect();
        Ok(SceneLayout {
            scenes,
            queries: nq,
            contexts: nc,
            mask: dev.upload(&mask, &[scenes, n])?,
            types: dev.upload(&types, &[1, n * d])?,
            query_rows: dev.upload(&query_rows, &[scenes * nq])?,
            real_rows: dev.upload(&real_rows, &[scenes * nq])?,
        })
    }

    /// The network output `[scenes, Nq, 10]` (in the config's objective's form) for tokens
    /// `[scenes, N, 24]` (queries first) at integer step t. Padded queries give zeros.
    pub fn forward(
        &self,
        dev: &Device,
        layout: &SceneLayout,
        tokens: &Tensor,
        t: usize,
    ) -> Result<Tensor> {
        let (s_n, nq) = (layout.scenes, layout.queries);
        let n = nq + layout.contexts;
        let d = self.config.d;
        if tokens.shape() != [s_n, n, TOKEN] {
            return Err(shape_err!(
                "forward",
                "tokens {:?} do not match the layout [{s_n}, {n}, {TOKEN}]",
                tokens.shape()
            ));
        }
        if t >= self.config.schedule.timesteps {
            return Err(Error::InvalidConfig(format!(
                "step {t} outside the schedule's 0..{}",
                self.config.schedule.timesteps
            )));
        }
        // Token encoder, then type and step embeddings.
        let h = self.linear(dev, tokens, "encoder.0", Activation::Gelu)?;
        let h = self.linear(dev, &h, "encoder.2", Activation::None)?;
        let h = dev.add_row(&h.reshape(&[s_n, n * d]).expect("len"), &layout.types, 0)?;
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
            let att = dev.attention(&qkv, &layout.mask, self.config.heads)?;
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
        let hq = dev.gather_rows(&x.reshape(&[s_n * n, d]).expect("len"), &layout.query_rows)?;
        let y = self.linear(dev, &hq, "decoder.0", Activation::Gelu)?;
        let y = self.linear(dev, &y, "decoder.2", Activation::None)?;
        let y = dev.gather_rows(&y, &layout.real_rows)?;
        Ok(y.reshape(&[s_n, nq, STATE]).expect("len"))
    }
}
