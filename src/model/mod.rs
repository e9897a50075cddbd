//! The denoiser eps_theta (SPEC section 6): configuration, weights, the transformer, and the
//! adapter that lets the bridge sampler run it over every chain.

pub mod config;
pub mod net;
pub mod pairs;
pub mod pointer;
pub mod transformer;
pub mod weights;

pub use config::{Decoder, ModelConfig};
pub use transformer::{Scenes, Transformer};
pub use weights::Weights;

use crate::backend::tensor::Tensor;
use crate::backend::Device;
use crate::bridge::{Denoiser, Objective, SampleOutput, Sampler, SamplerConfig, Schedule, STATE};
use crate::error::{shape_err, Result};
use crate::tokens::{TokenBatch, TOKEN};
use rayon::prelude::*;
use std::cell::RefCell;

/// The transformer over a token batch's episodes, each repeated over `chains` chains: the
/// sampler's [`Denoiser`]. The episodes are run in parts of [`episodes_per_part`] (one part
/// on a GPU; parts whose activations stay in cache on the native backend). With the pointer
/// decoder it keeps the assignment probabilities of the last call at t = 0 (the sampler's final
/// step).
pub struct BatchDenoiser<'a> {
    model: &'a Transformer,
    parts: Vec<Scenes>,
    final_assignment: RefCell<Option<Tensor>>,
}

impl<'a> BatchDenoiser<'a> {
    pub fn new(
        dev: &Device,
        model: &'a Transformer,
        batch: &TokenBatch,
        chains: usize,
    ) -> Result<Self> {
        let step = episodes_per_part(dev, batch, chains);
        let parts = if step >= batch.episodes {
            vec![model.scenes(dev, batch, chains)?]
        } else {
            (0..batch.episodes)
                .step_by(step)
                .map(|e| model.scenes(dev, &batch.slice(e..(e + step).min(batch.episodes)), chains))
                .collect::<Result<_>>()?
        };
        Ok(Self {
            model,
            parts,
            final_assignment: RefCell::new(None),
        })
    }

    /// The pointer decoder's p `[E*C*Nq, Nc+1]` of the last prediction at t = 0, if any.
    pub fn final_assignment(&self) -> Option<Tensor> {
        self.final_assignment.borrow().clone()
    }
}

impl Denoiser for BatchDenoiser<'_> {
    fn objective(&self) -> Objective {
        self.model.config.objective
    }

    fn predict(&self, dev: &Device, x_t: &Tensor, t: usize) -> Result<Tensor> {
        let (out, p) = match &self.parts[..] {
            [scenes] => self.model.forward(dev, scenes, x_t, t)?,
            parts => {
                // Each part's rows of x_t in, its outputs appended (states are episode-major).
                let x = dev.to_vec(x_t)?;
                let lens: Vec<usize> = parts
                    .iter()
                    .map(|s| s.episodes * s.chains * s.queries * STATE)
                    .collect();
                if lens.iter().sum::<usize>() != x.len() {
                    return Err(shape_err!(
                        "predict",
                        "states {:?} do not match the scenes",
                        x_t.shape()
                    ));
                }
                let starts: Vec<usize> = lens
                    .iter()
                    .scan(0, |o, &l| Some(std::mem::replace(o, *o + l)))
                    .collect();
                // The parts run side by side, each op of each part on all threads as well.
                let results = parts
                    .par_iter()
                    .zip(starts)
                    .map(|(scenes, start)| {
                        let shape = [scenes.episodes, scenes.chains, scenes.queries, STATE];
                        let len = shape.iter().product::<usize>();
                        let x_part = dev.upload(&x[start..start + len], &shape)?;
                        let (o, q) = self.model.forward(dev, scenes, &x_part, t)?;
                        Ok((dev.to_vec(&o)?, q.map(|q| dev.to_vec(&q)).transpose()?))
                    })
                    .collect::<Result<Vec<_>>>()?;
                let (mut out, mut p) = (Vec::with_capacity(x.len()), Vec::new());
                for (o, q) in results {
                    out.extend(o);
                    p.extend(q.unwrap_or_default());
                }
                let width = self.parts[0].contexts + 1;
                let p = match self.model.config.decoder {
                    Decoder::Pointer => Some(dev.from_vec(p, &[out.len() / STATE, width])?),
                    Decoder::Regress => None,
                };
                (dev.from_vec(out, x_t.shape())?, p)
            }
        };
        if t == 0 {
            *self.final_assignment.borrow_mut() = p;
        }
        Ok(out)
    }
}

/// Largest intermediate the sampler lets one chunk of episodes allocate (host memory or one GPU
/// binding, whichever is smaller).
const CHUNK_BYTES: u64 = 1 << 30;

/// Token rows of one part of the native backend's batch (whole episodes, at least one): the
/// parts run side by side, each small enough that its activations stay near its core. Measured
/// on the 2-core AVX-512 Xeon (small model, 1024 chains): 512 rows gave 6,500 chain-steps/s,
/// 2048 gave 6,100, one part of 16384 rows 4,800.
const CPU_PART_ROWS: usize = 512;

/// Episodes per part of a [`BatchDenoiser`]: all of them on a GPU, [`CPU_PART_ROWS`] token
/// rows' worth on the native backend.
pub fn episodes_per_part(dev: &Device, batch: &TokenBatch, chains: usize) -> usize {
    if dev.gpu().is_some() {
        return batch.episodes.max(1);
    }
    let tokens = (batch.query_tokens + batch.context_tokens).max(1);
    (CPU_PART_ROWS / (chains * tokens).max(1)).max(1)
}

/// Episodes per chunk of the sampler so that the widest activation, the feed-forward hidden
/// layer `[episodes * chains * tokens, 4d]`, fits one binding (and CHUNK_BYTES).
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

/// About the most host memory [`sample_batch`] takes for `batch` at `chains` chains, bytes: its
/// outputs (every chain's x0; with the pointer decoder each chain's choices and the averaged
/// assignment), one chunk's sampler states and token rows, and on the native backend the
/// activations of the parts that run at once (every activation of a layer: the residual
/// stream, q/k/v, attention's output and scores, the feed-forward hidden layer and packed
/// copies), and a pair bias's tensors. Measured on the small pointer model and the 20 shipped
/// episodes, maximum RSS against this: 1024 chains 0.20 against 0.28 GB, 8192 chains 1.41
/// against 1.43 GB (before pair biases).
pub fn sample_memory(dev: &Device, model: &Transformer, batch: &TokenBatch, chains: usize) -> u64 {
    let (b, c) = (batch.episodes as u64, chains as u64);
    let (nq, nc) = (batch.query_tokens as u64, batch.context_tokens as u64);
    // The outputs have the batch's columns, the work those some episode uses.
    let trimmed = batch.trimmed();
    let work = trimmed.as_ref().unwrap_or(batch);
    let (wq, wc) = (work.query_tokens as u64, work.context_tokens as u64);
    let (t, f) = ((wq + wc).max(1), 4u64);
    let (d, h) = (model.config.d as u64, model.config.heads as u64);
    let pointer = model.config.decoder == Decoder::Pointer;
    let outputs = b * c * nq * STATE as u64 * f
        + if pointer {
            b * c * nq * f + b * nq * (nc + 1) * f
        } else {
            0
        };
    let e = (episodes_per_chunk(dev, model, work, chains) as u64).min(b.max(1));
    let states = e * c * wq * (STATE as u64 + if pointer { wc + 1 } else { 0 }) * f;
    let chunk = if dev.gpu().is_some() {
        2 * states
    } else {
        let part = (episodes_per_part(dev, work, chains) as u64).min(e);
        let at_once = (rayon::current_num_threads() as u64).min(e.div_ceil(part));
        let per_row = f * (TOKEN as u64 + 12 * d + h * t);
        at_once * part * c * t * per_row + e * c * t * f * (TOKEN as u64 + d) + 4 * states
    };
    // With a pair bias, every layer's attention bias of the chunk stays resident, and the
    // comparisons (raw and standardised), the pair MLP's hidden layer (before and after its
    // GELU) and its outputs are made on the host for it.
    let pair = match &model.config.pair_bias {
        Some(_) => {
            let l = model.config.layers as u64;
            let per_pair = 2 * config::PAIR_FEATURES as u64 + 2 * config::PAIR_HIDDEN as u64;
            l * e * h * t * t * f + e * wq * (wc + 1) * f * (per_pair + l * h + 1)
        }
        None => 0,
    };
    outputs + chunk + pair
}

/// Samples every episode of `batch` with `config.chains` chains, in chunks of episodes that fit
/// the device; `on_chunk(done)` reports progress. Refused before any work when the machine has
/// less memory left than [`sample_memory`]. The noise of episode e depends on
/// `first_episode + e`, never on the chunking.
pub fn sample_batch(
    dev: &Device,
    model: &Transformer,
    batch: &TokenBatch,
    config: SamplerConfig,
    first_episode: usize,
    on_chunk: &mut dyn FnMut(usize),
) -> Result<SampleOutput> {
    config.validate()?;
    // The work follows the columns: trailing ones no episode uses are left out, and the
    // outputs padded back as the sampler leaves masked tokens.
    let full = batch;
    let trimmed = full.trimmed();
    let batch = trimmed.as_ref().unwrap_or(full);
    crate::backend::memory::check(
        sample_memory(dev, model, full, config.chains),
        &format!(
            "sampling {} episodes x {} chains",
            batch.episodes, config.chains
        ),
    )?;
    let schedule = Schedule::new(model.config.schedule)?;
    let sampler = Sampler {
        schedule: &schedule,
        config,
    };
    let step = episodes_per_chunk(dev, model, batch, config.chains);
    let (nq, width) = (batch.query_tokens, batch.context_tokens + 1);
    let mut x0 = Vec::with_capacity(batch.episodes * config.chains * nq * STATE);
    let mut assignment: Option<Vec<f32>> = None;
    let mut choices: Option<Vec<u32>> = None;
    for start in (0..batch.episodes).step_by(step) {
        let part = batch.slice(start..(start + step).min(batch.episodes));
        let denoiser = BatchDenoiser::new(dev, model, &part, config.chains)?;
        let x_big_t = dev.upload(&part.x_big_t(), &[part.episodes, part.query_tokens, STATE])?;
        let mask: Vec<u32> = part.query_mask.iter().map(|&m| m as u32).collect();
        let mask = dev.upload(&mask, &[part.episodes, part.query_tokens])?;
        let x = sampler.run(dev, &denoiser, &x_big_t, &mask, first_episode + start)?;
        x0.extend(dev.to_vec(&x)?);
        if let Some(p) = denoiser.final_assignment() {
            // Chain average of p: [E*C*Nq, Nc+1] -> [E, Nq, Nc+1].
            let p = dev.to_vec(&p)?;
            let c_n = config.chains;
            // Each chain's own choice: the argmax of its p (first of ties), [E, C, Nq].
            choices
                .get_or_insert_with(Vec::new)
                .extend(p.chunks(width).map(|row| {
                    row.iter()
                        .enumerate()
                        .fold((0, f32::NEG_INFINITY), |best, (j, &v)| {
                            if v > best.1 {
                                (j, v)
                            } else {
                                best
                            }
                        })
                        .0 as u32
                }));
            let out = assignment.get_or_insert_with(Vec::new);
            for e in 0..part.episodes {
                for k in 0..nq {
                    for j in 0..width {
                        let sum: f32 = (0..c_n)
                            .map(|c| p[((e * c_n + c) * nq + k) * width + j])
                            .sum();
                        out.push(sum / c_n as f32);
                    }
                }
            }
        }
        on_chunk(start + part.episodes);
    }
    let scale = batch
        .meta
        .as_ref()
        .map_or(model.config.position_scale, |m| m.position_scale);
    let (x0, assignment, choices) = match &trimmed {
        Some(t) => padded_back(full, t, config.chains, x0, assignment, choices),
        None => (x0, assignment, choices),
    };
    let nq = full.query_tokens;
    let mut out = SampleOutput::aggregate(x0, [batch.episodes, config.chains, nq], scale);
    out.assignment = assignment;
    out.choices = choices;
    Ok(out)
}

/// A trimmed batch's sampler outputs (`x0 [E, C, Nq', 10]`, the chain-averaged assignment
/// `[E, Nq', Nc' + 1]`, the choices `[E, C, Nq']`) as the full batch's would be: masked
/// tokens stay at x_T and have no assignment (choice 0); context column j stays j and the stay
/// column moves to the end.
fn padded_back(
    full: &TokenBatch,
    trimmed: &TokenBatch,
    chains: usize,
    x0: Vec<f32>,
    assignment: Option<Vec<f32>>,
    choices: Option<Vec<u32>>,
) -> (Vec<f32>, Option<Vec<f32>>, Option<Vec<u32>>) {
    let (fq, fc) = (full.query_tokens, full.context_tokens);
    let (nq, width) = (trimmed.query_tokens, trimmed.context_tokens + 1);
    let x_big_t = full.x_big_t();
    let x0 = (0..full.episodes * chains * fq)
        .flat_map(|r| {
            let (e, k) = (r / (chains * fq), r % fq);
            if k < nq {
                &x0[((r / fq) * nq + k) * STATE..][..STATE]
            } else {
                &x_big_t[(e * fq + k) * STATE..][..STATE]
            }
        })
        .copied()
        .collect();
    let assignment = assignment.map(|a| {
        let mut out = vec![0.0; full.episodes * fq * (fc + 1)];
        for (r, o) in out.chunks_mut(fc + 1).enumerate() {
            let k = r % fq;
            if k < nq {
                let p = &a[((r / fq) * nq + k) * width..][..width];
                o[..width - 1].copy_from_slice(&p[..width - 1]);
                o[fc] = p[width - 1];
            }
        }
        out
    });
    let choices = choices.map(|ch| {
        (0..full.episodes * chains * fq)
            .map(|r| {
                let k = r % fq;
                match (k < nq).then(|| ch[(r / fq) * nq + k] as usize) {
                    Some(j) if j == width - 1 => fc as u32,
                    Some(j) => j as u32,
                    None => 0,
                }
            })
            .collect()
    });
    (x0, assignment, choices)
}
