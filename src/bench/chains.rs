//! `unshuffle bench chains`: the sampler's throughput, chain-steps per second, for a number of
//! chains and the `small` and `paper` models, split into the transformer (token assembly and
//! forward pass), the reverse-step kernel, and the rest (host recording, submits, waits).
//! Each case is timed over a few seconds of steps, not whole 200-step runs.

use super::table;
use crate::backend::tensor::Tensor;
use crate::backend::Device;
use crate::bridge::{reverse_step, Denoiser, NoiseSource, Schedule, StepCoefficients, STATE};
use crate::error::Result;
use crate::model::{BatchDenoiser, Decoder, ModelConfig, Transformer, Weights};
use crate::tokens::{TokenBatch, TOKEN};
use std::time::Instant;

#[derive(Clone, Debug)]
pub struct Options {
    /// Total chains per case (episodes x chains per episode).
    pub chains: Vec<usize>,
    /// Chains per episode.
    pub chains_per_episode: usize,
    /// Query and context tokens per episode (16 tokens a scene in all).
    pub queries: usize,
    pub contexts: usize,
    pub configs: Vec<(String, ModelConfig)>,
    pub min_seconds: f64,
    /// Skip cases whose estimated step takes longer than this on the backend.
    pub max_seconds_per_step: f64,
    /// Every token real (what the PyTorch script times); otherwise some queries and contexts
    /// of each scene are padding, as in real batches.
    pub unpadded: bool,
    /// Runs `../shared/bench/pytorch_chains.py` (or another path) with this Python for every
    /// case, in the same run.
    pub pytorch: Option<PyTorch>,
    /// Times the transformer and PyTorch this many times in turn and reports the medians: on
    /// a shared machine one pair of runs can land in a slow minute for one side only.
    pub rounds: usize,
}

/// The PyTorch side of the comparison.
#[derive(Clone, Debug)]
pub struct PyTorch {
    pub python: std::path::PathBuf,
    pub script: std::path::PathBuf,
    /// `cpu` or `cuda`.
    pub device: String,
}

/// What the PyTorch script measured for one case.
#[derive(Clone, Debug, serde::Serialize, serde::Deserialize)]
pub struct PyTorchRow {
    pub chain_steps_per_s: f64,
    pub threads: usize,
    pub torch: String,
    pub device: String,
}

impl PyTorch {
    fn run(&self, config: &str, chains: usize, seconds: f64) -> Result<PyTorchRow> {
        let failed = |why: String| {
            crate::error::Error::InvalidConfig(format!(
                "{} {}: {why}",
                self.python.display(),
                self.script.display()
            ))
        };
        let out = std::process::Command::new(&self.python)
            .arg(&self.script)
            .args(["--config", config, "--chains", &chains.to_string()])
            .args(["--device", &self.device, "--seconds", &seconds.to_string()])
            .arg("--json")
            .output()
            .map_err(|e| failed(e.to_string()))?;
        if !out.status.success() {
            let err = String::from_utf8_lossy(&out.stderr);
            let last = err.lines().last().unwrap_or("no message").to_string();
            return Err(failed(format!("exited with {}: {last}", out.status)));
        }
        let text = String::from_utf8_lossy(&out.stdout);
        let line = text.lines().rev().find(|l| l.starts_with('{'));
        line.and_then(|l| serde_json::from_str(l).ok())
            .ok_or_else(|| failed(format!("no JSON result in its output: {text}")))
    }
}

impl Default for Options {
    fn default() -> Self {
        Self {
            chains: vec![64, 1024, 8192],
            chains_per_episode: 16,
            queries: 8,
            contexts: 8,
            configs: vec![
                ("small".to_string(), ModelConfig::small()),
                ("paper".to_string(), ModelConfig::paper()),
            ],
            min_seconds: 2.0,
            max_seconds_per_step: 5.0,
            unpadded: false,
            pytorch: None,
            rounds: 1,
        }
    }
}

#[derive(Clone, Debug, serde::Serialize)]
pub struct Row {
    pub config: String,
    pub chains: usize,
    pub episodes: usize,
    pub steps_timed: usize,
    pub step_ms: f64,
    /// Whole steps: transformer, reverse step and the rest.
    pub chain_steps_per_s: f64,
    /// The transformer alone (token assembly and forward pass): what the PyTorch script times.
    pub transformer_chain_steps_per_s: f64,
    /// FLOPs of one forward pass over all chains, per second of transformer time.
    pub transformer_gflops: f64,
    pub transformer_share: f64,
    pub step_kernel_share: f64,
    pub other_share: f64,
    /// `gpu-timestamps` for the two parts (the whole step is always wall-clock) or `wall`.
    pub timing: &'static str,
    /// The same case in PyTorch, run just after (its median rate over the rounds).
    pub pytorch: Option<PyTorchRow>,
    /// Each round's transformer rate over PyTorch's (empty without PyTorch).
    pub ratios: Vec<f64>,
}

/// The middle value (the mean of the two middle ones for an even count).
fn median(v: &[f64]) -> f64 {
    let mut v = v.to_vec();
    v.sort_by(f64::total_cmp);
    let n = v.len();
    (v[(n - 1) / 2] + v[n / 2]) / 2.0
}

#[derive(Clone, Debug, serde::Serialize)]
pub struct Report {
    pub backend: String,
    pub device: String,
    pub rows: Vec<Row>,
    pub skipped: Vec<String>,
    pub unpadded: bool,
    /// The CPU's name and the vector extensions used, for the record.
    pub host: String,
}

/// FLOPs of one dense forward pass (every token through every layer): per token and layer
/// 24 d^2 (qkv, out, two feed-forward) plus attention 4 N d; the encoder MLP 2 (24 d + d^2) per
/// token; the decoder 2 (d^2 + 10 d) per query.
pub fn forward_flops(c: &ModelConfig, scenes: usize, nq: usize, nc: usize) -> f64 {
    let (d, n) = (c.d as f64, (nq + nc) as f64);
    let per_token = c.layers as f64 * (24.0 * d * d + 4.0 * n * d) + 2.0 * (24.0 * d + d * d);
    scenes as f64 * (n * per_token + nq as f64 * 2.0 * (d * d + 10.0 * d))
}

/// The FLOPs [`forward_flops`] counts that the transformer skips: the regression decoder reads
/// only the real query tokens, so the last layer's out projection and feed-forward (18 d^2 a
/// token) and the decoder (2 (d^2 + 10 d) a query) run on those alone. `scenes` of `nq` query
/// and `nc` context slots, `real_queries` in all.
pub fn skipped_flops(c: &ModelConfig, scenes: usize, [nq, nc]: [usize; 2], real: usize) -> f64 {
    if c.decoder != Decoder::Regress {
        return 0.0;
    }
    let d = c.d as f64;
    let idle = |slots: usize| slots.saturating_sub(real) as f64;
    let layer = if c.layers > 0 {
        18.0 * d * d * idle(scenes * (nq + nc))
    } else {
        0.0
    };
    layer + 2.0 * (d * d + 10.0 * d) * idle(scenes * nq)
}

/// A deterministic synthetic batch: benchmark inputs only need plausible magnitudes. Padded:
/// up to two queries and one context of a scene are padding.
fn synthetic_batch(episodes: usize, nq: usize, nc: usize, unpadded: bool) -> TokenBatch {
    let value =
        |i: usize, salt: usize| (((i * 7919 + salt * 104_729) % 2001) as f32 / 1000.0 - 1.0) * 0.5;
    TokenBatch {
        episodes,
        query_tokens: nq,
        context_tokens: nc,
        query: (0..episodes * nq * TOKEN).map(|i| value(i, 1)).collect(),
        context: (0..episodes * nc * TOKEN).map(|i| value(i, 2)).collect(),
        query_mask: (0..episodes * nq)
            .map(|i| (unpadded || i % nq < nq - (i / nq) % 3) as u8)
            .collect(),
        context_mask: (0..episodes * nc)
            .map(|i| (unpadded || i % nc < nc - (i / nc) % 2) as u8)
            .collect(),
        meta: None,
        points: None,
    }
}

/// Runs `f` `k` times and returns seconds per call: GPU time between the recording's first and
/// last pass where the adapter has timestamps, else wall-clock to completion.
fn time_per_call(dev: &Device, k: usize, f: &mut dyn FnMut() -> Result<()>) -> Result<(f64, bool)> {
    let t = Instant::now();
    for _ in 0..k {
        f()?;
    }
    let gpu = match dev.gpu() {
        Some(ctx) => ctx.submit_timed(),
        None => None,
    };
    let wall = t.elapsed().as_secs_f64();
    Ok(match gpu {
        Some(g) => (g / k as f64, true),
        None => (wall / k as f64, false),
    })
}

pub fn run(dev: &Device, opts: &Options) -> Result<Report> {
    let expected_gflops = match dev.backend_name() {
        "fallback" => 4.0,
        "cpu" => 100.0,
        _ => f64::INFINITY,
    };
    let (nq, nc) = (opts.queries, opts.contexts);
    let mut rows = Vec::new();
    let mut skipped = Vec::new();
    for (name, config) in &opts.configs {
        for &total in &opts.chains {
            let chains = opts.chains_per_episode.min(total).max(1);
            let episodes = total.div_ceil(chains);
            let flops = forward_flops(config, episodes * chains, nq, nc);
            let estimate = flops / (expected_gflops * 1e9);
            if estimate > opts.max_seconds_per_step {
                skipped.push(format!(
                    "{name} with {total} chains: {:.0} GFLOP a step would take about {estimate:.0} s on {}",
                    flops / 1e9,
                    dev.backend_name()
                ));
                continue;
            }
            eprintln!("  {name}, {total} chains ({episodes} episodes x {chains})");
            let weights = Weights::init(config.clone(), 1)?;
            let model = Transformer::new(dev, &weights)?;
            let batch = synthetic_batch(episodes, nq, nc, opts.unpadded);
            let real_queries = batch.query_mask.iter().filter(|&&m| m != 0).count() * chains;
            let flops = flops - skipped_flops(config, episodes * chains, [nq, nc], real_queries);
            let denoiser = BatchDenoiser::new(dev, &model, &batch, chains)?;
            let schedule = Schedule::new(config.schedule)?;
            let x_big_t = dev.upload(&batch.x_big_t(), &[episodes, nq, STATE])?;
            let mask: Vec<u32> = batch.query_mask.iter().map(|&m| m as u32).collect();
            let mask = dev.upload(&mask, &[episodes, nq])?;
            let states: Vec<f32> = (0..episodes * chains)
                .flat_map(|s| batch.x_big_t()[(s / chains) * nq * STATE..][..nq * STATE].to_vec())
                .collect();
            let x0: Tensor = dev.upload(&states, &[episodes, chains, nq, STATE])?;
            let coef = StepCoefficients::new(&schedule, 500, 495, 1.0);
            let noise = NoiseSource {
                key: [1, 2],
                step_index: 7,
                first_episode: 0,
            };
            let full_step = |x: &Tensor| -> Result<Tensor> {
                let out = denoiser.predict(dev, x, 500)?;
                reverse_step(dev, coef, noise, x, &out, &x_big_t, &mask)
            };
            // Warm-up: pipelines, pools, caches; its time sets how many steps to measure.
            let t = Instant::now();
            let warm = full_step(&x0)?;
            dev.to_vec(&warm)?;
            let k = ((opts.min_seconds / t.elapsed().as_secs_f64()).ceil() as usize).clamp(2, 200);
            // Whole steps, chained as in the sampler, wall-clock to completion.
            let t = Instant::now();
            let mut x = x0.clone();
            for _ in 0..k {
                x = full_step(&x)?;
            }
            dev.to_vec(&x)?;
            let step = t.elapsed().as_secs_f64() / k as f64;
            let out = denoiser.predict(dev, &x0, 500)?;
            let (kernel, _) = time_per_call(dev, k, &mut || {
                reverse_step(dev, coef, noise, &x0, &out, &x_big_t, &mask).map(drop)
            })?;
            // The transformer, then PyTorch, in turn.
            let (mut ours, mut theirs) = (Vec::new(), Vec::new());
            let mut gpu_timed = false;
            for round in 1..=opts.rounds.max(1) {
                let (t, timed) =
                    time_per_call(dev, k, &mut || denoiser.predict(dev, &x0, 500).map(drop))?;
                ours.push(t);
                gpu_timed = timed;
                if let Some(py) = &opts.pytorch {
                    eprintln!(
                        "  ... the same in PyTorch on {} (round {round} of {})",
                        py.device, opts.rounds
                    );
                    theirs.push(py.run(name, episodes * chains, opts.min_seconds)?);
                }
            }
            let transformer = median(&ours);
            let rate = |t: f64| (episodes * chains) as f64 / t;
            let ratios: Vec<f64> = (ours.iter().zip(&theirs))
                .map(|(&t, py)| rate(t) / py.chain_steps_per_s)
                .collect();
            let pytorch = theirs.first().cloned().map(|first| PyTorchRow {
                chain_steps_per_s: median(
                    &theirs
                        .iter()
                        .map(|p| p.chain_steps_per_s)
                        .collect::<Vec<_>>(),
                ),
                ..first
            });
            rows.push(Row {
                config: name.to_string(),
                chains: episodes * chains,
                episodes,
                steps_timed: k,
                step_ms: step * 1e3,
                chain_steps_per_s: (episodes * chains) as f64 / step,
                transformer_chain_steps_per_s: (episodes * chains) as f64 / transformer,
                transformer_gflops: flops / transformer / 1e9,
                transformer_share: transformer / step,
                step_kernel_share: kernel / step,
                other_share: (1.0 - (transformer + kernel) / step).max(0.0),
                timing: if gpu_timed { "gpu-timestamps" } else { "wall" },
                pytorch,
                ratios,
            });
        }
    }
    Ok(Report {
        backend: dev.backend_name().to_string(),
        device: dev.describe(),
        rows,
        skipped,
        unpadded: opts.unpadded,
        host: super::machine::host_description(),
    })
}

impl Report {
    pub fn to_table(&self) -> String {
        let header = [
            "config",
            "chains",
            "episodes",
            "steps",
            "ms/step",
            "chain-steps/s",
            "transformer chain-steps/s",
            "transformer GFLOP/s",
            "transformer %",
            "step kernel %",
            "other %",
            "timing",
        ];
        let rows: Vec<Vec<String>> = self
            .rows
            .iter()
            .map(|r| {
                vec![
                    r.config.clone(),
                    r.chains.to_string(),
                    r.episodes.to_string(),
                    r.steps_timed.to_string(),
                    format!("{:.2}", r.step_ms),
                    format!("{:.0}", r.chain_steps_per_s),
                    format!("{:.0}", r.transformer_chain_steps_per_s),
                    format!("{:.1}", r.transformer_gflops),
                    format!("{:.1}", 100.0 * r.transformer_share),
                    format!("{:.1}", 100.0 * r.step_kernel_share),
                    format!("{:.1}", 100.0 * r.other_share),
                    r.timing.to_string(),
                ]
            })
            .collect();
        let scenes = if self.unpadded {
            "unpadded scenes"
        } else {
            "padded scenes"
        };
        let mut out = format!(
            "backend: {}
host: {}
{scenes}

",
            self.device, self.host
        );
        out.push_str(&table(&header, &rows));
        let against: Vec<Vec<String>> = self
            .rows
            .iter()
            .filter_map(|r| {
                let py = r.pytorch.as_ref()?;
                Some(vec![
                    r.config.clone(),
                    r.chains.to_string(),
                    format!("{:.0}", r.transformer_chain_steps_per_s),
                    format!("{:.0}", py.chain_steps_per_s),
                    match r.ratios.len() {
                        0 | 1 => format!("{:.2}x", r.ratios.first().copied().unwrap_or(f64::NAN)),
                        n => {
                            let (lo, hi) = r
                                .ratios
                                .iter()
                                .fold((f64::MAX, f64::MIN), |(a, b), &x| (a.min(x), b.max(x)));
                            format!("{:.2}x ({lo:.2}-{hi:.2}x, {n} rounds)", median(&r.ratios))
                        }
                    },
                    format!(
                        "PyTorch {} on {}, {} threads",
                        py.torch, py.device, py.threads
                    ),
                ])
            })
            .collect();
        if !against.is_empty() {
            out.push_str(
                "\n\nthe forward pass against PyTorch eager, same shapes, same run (rates: \
                 medians over the rounds; ratio: the median of each round's, and their range):\n",
            );
            let header = [
                "config",
                "chains",
                "unshuffle",
                "PyTorch",
                "ratio",
                "PyTorch side",
            ];
            out.push_str(&table(&header, &against));
        }
        for s in &self.skipped {
            out.push_str(&format!("\nskipped: {s}"));
        }
        out
    }
}
