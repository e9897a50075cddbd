//! The denoiser eps_theta (SPEC section 6): configuration, weights, the transformer, and the
//! adapter that lets the bridge sampler run it over every chain.

pub mod config;
pub mod tokens;
pub mod transformer;
pub mod weights;

pub use config::{Decoder, ModelConfig};
pub use transformer::{SceneLayout, Transformer};
pub use weights::Weights;

use crate::backend::Device;
use crate::bridge::{Denoiser, Objective, SampleOutput, Sampler, SamplerConfig, Schedule, STATE};
use crate::error::Result;
use crate::io::tokens::{TokenBatch, TOKEN};
use crate::tensor::Tensor;

/// The transformer over a token batch's episodes, each repeated over `chains` chains: the
/// sampler's [`Denoiser`].
pub struct BatchDenoiser<'a> {
    model: &'a Transformer,
    layout: SceneLayout,
    query: Tensor,
    context: Tensor,
    episodes: usize,
    chains: usize,
}

impl<'a> BatchDenoiser<'a> {
    pub fn new(
        dev: &Device,
        model: &'a Transformer,
        batch: &TokenBatch,
        chains: usize,
    ) -> Result<Self> {
        let (e, nq, nc) = (batch.episodes, batch.query_tokens, batch.context_tokens);
        Ok(Self {
            model,
            layout: model.layout(dev, &batch.query_mask, &batch.context_mask, e, chains)?,
            query: dev.upload(&batch.query, &[e, nq, TOKEN])?,
            context: dev.upload(&batch.context, &[e, nc, TOKEN])?,
            episodes: e,
            chains,
        })
    }
}

impl Denoiser for BatchDenoiser<'_> {
    fn objective(&self) -> Objective {
        self.model.config.objective
    }

    fn predict(&self, dev: &Device, x_t: &Tensor, t: usize) -> Result<Tensor> {
        let tokens = tokens::assemble(
            dev,
            x_t,
            &self.query,
            &self.context,
            self.model.config.slot_bits(),
        )?;
        let out = self.model.forward(dev, &self.layout, &tokens, t)?;
        Ok(out
            .reshape(&[self.episodes, self.chains, self.layout.queries, STATE])
            .expect("len"))
    }
}

/// Largest intermediate the sampler lets one chunk of episodes allocate (host memory or one GPU
/// binding, whichever is smaller).
const CHUNK_BYTES: u64 = 1 << 30;

/// Episodes per chunk so that the widest activation, the feed-forward hidden layer
/// `[episodes * chains * tokens, 4d]`, fits one binding (and CHUNK_BYTES).
pub fn episodes_per_chunk(
    dev: &Device,
    model: &Transformer,
    batch: &TokenBatch,
    chains: usize,
) -> usize {
    let tokens = (batch.query_tokens + batch.context_tokens).max(1);
    let per_episode = (chains * tokens * 4 * model.config.d * 4) as u64;
    let budget = dev
        .gpu()
        .map_or(CHUNK_BYTES, |g| g.max_binding().min(CHUNK_BYTES));
    ((budget / per_episode.max(1)) as usize).max(1)
}

/// Samples every episode of `batch` with `config.chains` chains, in chunks of episodes that fit
/// the device; `on_chunk(done)` reports progress. The noise of episode e depends on
/// `first_episode + e`, never on the chunking.
pub fn sample_batch(
    dev: &Device,
    model: &Transformer,
    batch: &TokenBatch,
    config: SamplerConfig,
    first_episode: usize,
    on_chunk: &mut dyn FnMut(usize),
) -> Result<SampleOutput> {
    let schedule = Schedule::new(model.config.schedule)?;
    let sampler = Sampler {
        schedule: &schedule,
        config,
    };
    let step = episodes_per_chunk(dev, model, batch, config.chains);
    let mut x0 = Vec::with_capacity(batch.episodes * config.chains * batch.query_tokens * STATE);
    for start in (0..batch.episodes).step_by(step) {
        let part = batch.slice(start..(start + step).min(batch.episodes));
        let denoiser = BatchDenoiser::new(dev, model, &part, config.chains)?;
        let x_big_t = dev.upload(&part.x_big_t(), &[part.episodes, part.query_tokens, STATE])?;
        let mask: Vec<u32> = part.query_mask.iter().map(|&m| m as u32).collect();
        let mask = dev.upload(&mask, &[part.episodes, part.query_tokens])?;
        let x = sampler.run(dev, &denoiser, &x_big_t, &mask, first_episode + start)?;
        x0.extend(dev.to_vec(&x)?);
        on_chunk(start + part.episodes);
    }
    let scale = batch
        .meta
        .as_ref()
        .map_or(model.config.position_scale, |m| m.position_scale);
    Ok(SampleOutput::aggregate(
        x0,
        [batch.episodes, config.chains, batch.query_tokens],
        scale,
    ))
}
