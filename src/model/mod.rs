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
use crate::bridge::{Denoiser, Objective, STATE};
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
