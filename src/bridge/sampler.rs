//! The bridge sampler: C chains per episode, S reverse steps from x_T (SPEC.md section 7).
//!
//! On a GPU backend the whole loop (denoiser forward and step kernel, S times) is recorded
//! without a readback between steps; every intermediate is a pool buffer whose shape repeats each
//! step, so the buffers of the first step serve all the others (allocated once per batch).

use super::step::{reverse_step, NoiseSource, StepCoefficients, STATE};
use super::{Objective, Schedule};
use crate::backend::tensor::Tensor;
use crate::backend::Device;
use crate::error::{shape_err, Error, Result};
use crate::rng::key_of;

/// The network inside the loop, seen by the sampler: states in, objective outputs out.
pub trait Denoiser {
    /// What [`Denoiser::predict`] returns (grad: x_t - x0_hat, ...).
    fn objective(&self) -> Objective;

    /// The output `[episodes, chains, tokens, 10]` for the states x_t of the same shape at
    /// integer step t. Padded query tokens may hold anything: the step keeps their state.
    fn predict(&self, dev: &Device, x_t: &Tensor, t: usize) -> Result<Tensor>;
}

/// Sampling settings; defaults are SPEC's (200 steps, eta 1).
#[derive(Clone, Copy, Debug, PartialEq, serde::Serialize, serde::Deserialize)]
pub struct SamplerConfig {
    /// S, the length of the step list (3..=T).
    pub sample_steps: usize,
    /// Scale of the added noise (0 makes all chains of an episode equal).
    pub eta: f64,
    /// C, chains per episode.
    pub chains: usize,
    pub seed: u64,
}

impl Default for SamplerConfig {
    fn default() -> Self {
        Self {
            sample_steps: 200,
            eta: 1.0,
            chains: 16,
            seed: 0,
        }
    }
}

/// The most chains per episode a sampler takes.
pub const MAX_CHAINS: usize = 1 << 20;

impl SamplerConfig {
    /// Checks the settings before anything is allocated for them.
    pub fn validate(&self) -> Result<()> {
        if !(1..=MAX_CHAINS).contains(&self.chains) {
            return Err(Error::InvalidConfig(format!(
                "chains {}: 1 to {MAX_CHAINS} per episode",
                self.chains
            )));
        }
        if self.sample_steps < 3 {
            return Err(Error::InvalidConfig(format!(
                "sample steps {}: at least 3 (and at most the schedule's T)",
                self.sample_steps
            )));
        }
        if !(self.eta.is_finite() && self.eta >= 0.0) {
            return Err(Error::InvalidConfig(format!(
                "eta {}: must be finite and not negative",
                self.eta
            )));
        }
        Ok(())
    }
}

pub struct Sampler<'a> {
    pub schedule: &'a Schedule,
    pub config: SamplerConfig,
}

impl Sampler<'_> {
    /// Runs every chain from x_T. x_T `[episodes, tokens, 10]`, mask `[episodes, tokens]`;
    /// `first_episode` is the index of the batch's first episode in the whole input set (the
    /// noise depends on it, so batching never changes results). Returns the final states
    /// `[episodes, chains, tokens, 10]`, still on the device.
    pub fn run(
        &self,
        dev: &Device,
        denoiser: &dyn Denoiser,
        x_big_t: &Tensor,
        mask: &Tensor<u32>,
        first_episode: usize,
    ) -> Result<Tensor> {
        self.run_traced(dev, denoiser, x_big_t, mask, first_episode, &mut |_, _| {
            Ok(())
        })
    }

    /// [`Sampler::run`], calling `trace(i, x)` with the state after step i of the step list
    /// (tests read every intermediate state through it; a trace that reads back forces a
    /// submit per step).
    pub fn run_traced(
        &self,
        dev: &Device,
        denoiser: &dyn Denoiser,
        x_big_t: &Tensor,
        mask: &Tensor<u32>,
        first_episode: usize,
        trace: &mut dyn FnMut(usize, &Tensor) -> Result<()>,
    ) -> Result<Tensor> {
        let s = x_big_t.shape();
        if s.len() != 3 || s[2] != STATE {
            return Err(shape_err!(
                "sample",
                "x_T {s:?} should be [episodes, tokens, {STATE}]"
            ));
        }
        let (episodes, tokens, chains) = (s[0], s[1], self.config.chains);
        self.config.validate()?;
        let steps = self.schedule.sample_steps(self.config.sample_steps)?;
        // x_{T-1} = x_T in every chain, no noise: row (e, c, k) of the state is row (e, k) of x_T.
        let rows: Vec<u32> = (0..episodes * chains * tokens)
            .map(|r| ((r / (chains * tokens)) * tokens + r % tokens) as u32)
            .collect();
        let rows = dev.upload(&rows, &[rows.len()])?;
        let flat_t = x_big_t
            .reshape(&[episodes * tokens, STATE])
            .expect("same length");
        let mut x = dev
            .gather_rows(&flat_t, &rows)?
            .reshape(&[episodes, chains, tokens, STATE])
            .expect("same length");
        let key = key_of(self.config.seed);
        for (i, &t) in steps.iter().enumerate() {
            let out = denoiser.predict(dev, &x, t)?;
            let n = steps.get(i + 1).copied().unwrap_or(0);
            let coef = StepCoefficients::new(self.schedule, t, n, self.config.eta).for_output(
                denoiser.objective(),
                self.schedule,
                t,
            );
            let noise = NoiseSource {
                key,
                step_index: i as u32,
                first_episode: first_episode as u32,
            };
            x = reverse_step(dev, coef, noise, &x, &out, x_big_t, mask)?;
            trace(i, &x)?;
        }
        Ok(x)
    }
}

/// The chains' results of a batch and their aggregate per query token (token units, except the
/// spread).
#[derive(Clone, Debug)]
pub struct SampleOutput {
    pub episodes: usize,
    pub chains: usize,
    pub tokens: usize,
    /// `[episodes, chains, tokens, 10]`.
    pub x0: Vec<f32>,
    /// Mean of the chains' final states `[episodes, tokens, 10]`.
    pub mean: Vec<f32>,
    /// RMS distance of the chains' means mu~ from their average, in metres `[episodes, tokens]`.
    pub spread: Vec<f32>,
    /// With the pointer decoder: the chain-averaged assignment probabilities of the final step
    /// `[episodes, tokens, contexts + 1]` (last column: stay).
    pub assignment: Option<Vec<f32>>,
    /// With the pointer decoder: each chain's own choice at the final step, the argmax of its
    /// probabilities `[episodes, chains, tokens]` (`contexts`: stay).
    pub choices: Option<Vec<u32>>,
}

impl SampleOutput {
    /// Aggregates final states `[episodes, chains, tokens, 10]`; `position_scale` (s_p, metres
    /// per token unit, SPEC section 5) turns the spread into metres.
    pub fn aggregate(x0: Vec<f32>, shape: [usize; 3], position_scale: f64) -> Self {
        let [episodes, chains, tokens] = shape;
        assert_eq!(x0.len(), episodes * chains * tokens * STATE, "state length");
        let at = |e: usize, c: usize, k: usize, d: usize| {
            x0[((e * chains + c) * tokens + k) * STATE + d] as f64
        };
        let mut mean = vec![0.0f32; episodes * tokens * STATE];
        let mut spread = vec![0.0f32; episodes * tokens];
        for e in 0..episodes {
            for k in 0..tokens {
                let m: Vec<f64> = (0..STATE)
                    .map(|d| (0..chains).map(|c| at(e, c, k, d)).sum::<f64>() / chains as f64)
                    .collect();
                let ms: f64 = (0..chains)
                    .map(|c| (0..3).map(|d| (at(e, c, k, d) - m[d]).powi(2)).sum::<f64>())
                    .sum::<f64>()
                    / chains as f64;
                for d in 0..STATE {
                    mean[(e * tokens + k) * STATE + d] = m[d] as f32;
                }
                spread[e * tokens + k] = (ms.sqrt() * position_scale) as f32;
            }
        }
        Self {
            episodes,
            chains,
            tokens,
            x0,
            mean,
            spread,
            assignment: None,
            choices: None,
        }
    }
}
