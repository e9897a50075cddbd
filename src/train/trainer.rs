//! The training loop (Algorithm 1): sample episodes, a step t per episode, noise, the forward
//! bridge sample, the loss on the objective's target, an Adam step. Every random draw is Philox
//! keyed by (seed, step), so a run is deterministic and `--resume` continues bit for bit.

use super::adam::Adam;
use super::backprop::loss_and_grads;
pub use super::batch::{assemble_on_host, fixed_batch};
use super::batch::{batch, draw, fixed_draws, Draws};
use super::config::TrainConfig;
use super::plot::loss_plot;
use crate::bridge::Schedule;
use crate::error::{Error, Result};
use crate::io::fingerprint::Fingerprint;
use crate::io::Output;
use crate::model::{Decoder, ModelConfig, Weights};
use crate::rng::key_of;
use crate::tokens::TokenDataset;
use std::collections::HashMap;
use std::io::Write;
use std::path::{Path, PathBuf};

/// Where a run writes: the weights, the weights of the lowest validation loss so far, the
/// optimiser checkpoint, the loss curve (JSONL and PNG).
pub struct RunFiles {
    pub weights: PathBuf,
    pub best: PathBuf,
    pub optimizer: PathBuf,
    pub log: PathBuf,
    pub plot: PathBuf,
    /// What the run reads (the data sets' directories), which it must not write over.
    pub inputs: Vec<PathBuf>,
}

impl RunFiles {
    pub fn beside(weights: &Path) -> Self {
        Self {
            weights: weights.to_path_buf(),
            best: weights.with_extension("best.safetensors"),
            optimizer: weights.with_extension("opt.safetensors"),
            log: weights.with_extension("loss.jsonl"),
            plot: weights.with_extension("loss.png"),
            inputs: Vec::new(),
        }
    }

    /// The run's files, claimed for writing ([`Output::files`]).
    pub fn claim(&self) -> Result<Output> {
        let siblings = [&self.best, &self.optimizer, &self.log, &self.plot].map(PathBuf::as_path);
        let inputs: Vec<&Path> = self.inputs.iter().map(PathBuf::as_path).collect();
        Output::files(&self.weights, &siblings, &inputs)
    }
}

#[derive(Clone, Debug, serde::Serialize, serde::Deserialize)]
pub struct LogLine {
    pub step: u64,
    pub loss: f64,
    #[serde(skip_serializing_if = "Option::is_none", default)]
    pub val_loss: Option<f64>,
    #[serde(skip_serializing_if = "Option::is_none", default)]
    pub val_zero_loss: Option<f64>,
}

#[derive(Clone, Debug, serde::Serialize)]
pub struct TrainReport {
    pub steps: u64,
    pub final_loss: f64,
    pub val_loss: f64,
    /// The validation loss of predicting zero, the bar to beat.
    pub val_zero_loss: f64,
    /// The lowest validation loss of the run and its step (the weights in `RunFiles::best`).
    pub best_val: Option<(u64, f64)>,
    pub seconds: f64,
}

/// Mean validation loss and the zero-prediction loss, over the first `val_episodes` episodes at
/// fixed steps and noise.
pub fn validate(w: &Weights, val: &TokenDataset, cfg: &TrainConfig) -> Result<(f64, f64)> {
    let schedule = Schedule::new(w.config.schedule)?;
    let n = val.batch.episodes.min(cfg.val_episodes).max(1);
    let (mut loss, mut zero, mut parts) = (0.0, 0.0, 0.0);
    for start in (0..n).step_by(cfg.batch.max(1)) {
        let episodes: Vec<usize> = (start..(start + cfg.batch).min(n)).collect();
        let (key, ts) = fixed_draws(cfg, &schedule, &episodes);
        let (b, z) = batch(w, &schedule, val, &episodes, &ts, key, 0, Draws::fixed(cfg));
        let weight = episodes.len() as f64;
        loss += loss_and_grads(w, &b)?.0 * weight;
        zero += z * weight;
        parts += weight;
    }
    Ok((loss / parts, zero / parts))
}

/// What a run's checkpoint (`W.opt.safetensors`) holds: the step, the optimiser's state, the
/// weights of that step (`w.` tensors) and what the run was started with. It is written last
/// of a checkpoint's files and in one rename, so it is the commit point: whatever a kill
/// leaves, the checkpoint file is whole and consistent with itself.
struct Checkpoint {
    step: u64,
    adam: Adam,
    weights: Weights,
    train: TrainConfig,
    /// [`fingerprint`] of the training set.
    data: u64,
}

/// FNV-1a over a token set's tokens and masks: tells a resume that its data changed.
fn fingerprint(data: &TokenDataset) -> u64 {
    let b = &data.batch;
    let bytes = [
        bytemuck::cast_slice::<f32, u8>(&b.query),
        bytemuck::cast_slice(&b.context),
        &b.query_mask,
        &b.context_mask,
        bytemuck::cast_slice(&data.target),
    ];
    bytes
        .iter()
        .fold(Fingerprint::default(), |h, chunk| h.bytes(chunk))
        .value()
}

fn save_checkpoint(out: &Output, path: &Path, c: &Checkpoint) -> Result<()> {
    let mut views = c.weights.views("w.");
    for (prefix, map) in [("m", &c.adam.m), ("v", &c.adam.v)] {
        for (name, data) in map {
            let view = safetensors::tensor::TensorView::new(
                safetensors::Dtype::F32,
                vec![data.len()],
                bytemuck::cast_slice(data),
            )
            .expect("1-D view");
            views.push((format!("{prefix}.{name}"), view));
        }
    }
    let meta = HashMap::from([
        ("step".to_string(), c.step.to_string()),
        ("adam_t".to_string(), c.adam.t.to_string()),
        (
            "train".to_string(),
            serde_json::to_string(&c.train).expect("config serialises"),
        ),
        ("config".to_string(), c.weights.config_json()),
        ("data".to_string(), c.data.to_string()),
    ]);
    let bytes = safetensors::serialize(views, Some(meta)).map_err(|e| Error::Format {
        path: path.into(),
        msg: e.to_string(),
    })?;
    out.write_beside(path, &bytes)
}

fn load_checkpoint(path: &Path, lr: f64) -> Result<Checkpoint> {
    let bad = |msg: String| Error::Format {
        path: path.into(),
        msg,
    };
    let bytes = std::fs::read(path).map_err(Error::io(path))?;
    let st = safetensors::SafeTensors::deserialize(&bytes)
        .map_err(|e| bad(format!("not a checkpoint: {e}")))?;
    let (_, meta) =
        safetensors::SafeTensors::read_metadata(&bytes).map_err(|e| bad(e.to_string()))?;
    let text = |k: &str| meta.metadata().as_ref().and_then(|m| m.get(k)).cloned();
    let number = |k: &str| {
        text(k).and_then(|v| v.parse::<u64>().ok()).ok_or_else(|| {
            bad(format!(
                "no `{k}` in the metadata (a checkpoint of an older build?)"
            ))
        })
    };
    let (step, t, data) = (number("step")?, number("adam_t")?, number("data")?);
    let train: TrainConfig = serde_json::from_str(&text("train").unwrap_or_default())
        .map_err(|e| bad(format!("training config: {e}")))?;
    let weights = Weights::from_safetensors(path, &bytes, "w.")?;
    let mut adam = Adam::new(lr);
    adam.t = t;
    for (name, view) in st.tensors() {
        let data = || -> Vec<f32> { bytemuck::pod_collect_to_vec(view.data()) };
        match name.split_once('.') {
            Some(("m", p)) => adam.m.insert(p.to_string(), data()),
            Some(("v", p)) => adam.v.insert(p.to_string(), data()),
            Some(("w", _)) => None,
            _ => return Err(bad(format!("unexpected tensor `{name}`"))),
        };
    }
    for (name, p) in &weights.params {
        for (which, map) in [("m", &adam.m), ("v", &adam.v)] {
            if map.get(name).is_some_and(|v| v.len() != p.data.len()) {
                return Err(bad(format!("`{which}.{name}` does not match its weights")));
            }
        }
    }
    Ok(Checkpoint {
        step,
        adam,
        weights,
        train,
        data,
    })
}

/// What differs between a checkpoint's run and the one asked to resume it (empty: nothing):
/// every field of the model config and of the training settings (but the steps to reach and
/// how often to checkpoint, which a resume may change), and the data's fingerprint.
fn differences(c: &Checkpoint, model: &ModelConfig, cfg: &TrainConfig, data: u64) -> Vec<String> {
    let fields = |v: serde_json::Value| match v {
        serde_json::Value::Object(m) => m,
        _ => unreachable!("configs serialise as objects"),
    };
    let then = [
        fields(serde_json::to_value(&c.weights.config).expect("config")),
        fields(serde_json::to_value(&c.train).expect("config")),
    ];
    let now = [
        fields(serde_json::to_value(model).expect("config")),
        fields(serde_json::to_value(cfg).expect("config")),
    ];
    let mut out: Vec<String> = then
        .iter()
        .zip(&now)
        .flat_map(|(a, b)| {
            a.iter().filter_map(move |(name, was)| {
                let is = b.get(name).unwrap_or(&serde_json::Value::Null);
                (was != is && !["steps", "checkpoint_every"].contains(&name.as_str()))
                    .then(|| format!("{name}: {was} in the checkpoint, {is} now"))
            })
        })
        .collect();
    if c.data != data {
        out.push(format!(
            "training data: fingerprint {:016x} in the checkpoint, {data:016x} now",
            c.data
        ));
    }
    out
}

fn read_log(path: &Path, done: u64) -> Vec<LogLine> {
    std::fs::read_to_string(path)
        .unwrap_or_default()
        .lines()
        .filter_map(|l| serde_json::from_str::<LogLine>(l).ok())
        .filter(|l| l.step <= done)
        .collect()
}

fn write_log(out: &Output, files: &RunFiles, log: &[LogLine]) -> Result<()> {
    let mut text = Vec::new();
    for l in log {
        writeln!(text, "{}", serde_json::to_string(l).expect("log line")).expect("in memory");
    }
    out.write_beside(&files.log, &text)?;
    let train: Vec<(u64, f64)> = log.iter().map(|l| (l.step, l.loss)).collect();
    let val: Vec<(u64, f64)> = log
        .iter()
        .filter_map(|l| l.val_loss.map(|v| (l.step, v)))
        .collect();
    let png = loss_plot(&train, &val).encode_png(&files.plot)?;
    out.write_beside(&files.plot, &png)
}

/// How a run starts.
#[derive(Clone, Copy, Debug, PartialEq, Eq)]
pub enum Start {
    /// A new run; refused where the files of one are already.
    New,
    /// Continue the run from its checkpoint, bit for bit; refused where the checkpoint's run
    /// differs from this one (model, seed, batch, lr, augmentation, validation, data).
    Resume,
    /// A new run over an old one's files.
    Overwrite,
}

/// Trains `weights` (fresh; with [`Start::Resume`] the checkpoint's are taken, after checking
/// that they are of the same model) for `cfg.steps` steps in all. `on_step(step, loss)`
/// reports progress. The run claims its files ([`RunFiles::claim`]) before anything else: their
/// lock is held while it writes.
pub fn train(
    mut weights: Weights,
    data: &TokenDataset,
    val: &TokenDataset,
    cfg: &TrainConfig,
    files: &RunFiles,
    begin: Start,
    on_step: &mut dyn FnMut(u64, f64),
) -> Result<TrainReport> {
    cfg.validate()?;
    if cfg.pairing > 0.0 && weights.config.decoder != Decoder::Pointer {
        return Err(Error::InvalidConfig(format!(
            "a pairing loss (weight {}) needs the pointer decoder; this model's is {:?}",
            cfg.pairing, weights.config.decoder
        )));
    }
    if data.batch.episodes == 0 || val.batch.episodes == 0 {
        return Err(Error::InvalidConfig(format!(
            "the training set has {} episodes and the validation set {}: both need some",
            data.batch.episodes, val.batch.episodes
        )));
    }
    let out = &files.claim()?;
    let data_print = fingerprint(data);
    let (mut adam, start) = match begin {
        Start::Resume => {
            if !files.optimizer.exists() {
                return Err(Error::Format {
                    path: files.optimizer.clone(),
                    msg: "no checkpoint to resume (a run writes its first after \
                          --checkpoint-every steps); start without --resume"
                        .into(),
                });
            }
            let c = load_checkpoint(&files.optimizer, cfg.lr)?;
            let differ = differences(&c, &weights.config, cfg, data_print);
            if !differ.is_empty() {
                return Err(Error::InvalidConfig(format!(
                    "cannot resume {}: {}",
                    files.optimizer.display(),
                    differ.join("; ")
                )));
            }
            weights = c.weights;
            (c.adam, c.step)
        }
        // Every run that got as far as one checkpoint has its checkpoint file; weights without
        // one are of a run killed before its first checkpoint, which starts over.
        Start::New if files.optimizer.exists() => {
            return Err(Error::InvalidConfig(format!(
                "{} already holds a run: --resume continues it, --force starts over",
                files.weights.display()
            )));
        }
        Start::New | Start::Overwrite => (Adam::new(cfg.lr), 0),
    };
    let resume = begin == Start::Resume;
    let mut log = if resume {
        read_log(&files.log, start)
    } else {
        Vec::new()
    };
    // A resumed run's best so far is in its log (the best file was written at that step; steps
    // after the checkpoint are replayed bit for bit, so they write it again where they beat it).
    let mut best = log
        .iter()
        .filter_map(|l| l.val_loss.map(|v| (l.step, v)))
        .min_by(|a, b| a.1.total_cmp(&b.1));
    let schedule = Schedule::new(weights.config.schedule)?;
    let key = key_of(cfg.seed);
    let n_data = data.batch.episodes;
    if n_data == 0 {
        return Err(Error::InvalidConfig(
            "the training set has no episodes".into(),
        ));
    }
    let t0 = std::time::Instant::now();
    let mut last = f64::NAN;
    for step in start..cfg.steps {
        let s = step as u32;
        let episodes: Vec<usize> = (0..cfg.batch as u32)
            .map(|i| draw(key, [s, i, 0, 3]) as usize % n_data)
            .collect();
        let ts: Vec<usize> = (0..cfg.batch as u32)
            .map(|i| draw(key, [s, i, 1, 3]) as usize % schedule.timesteps())
            .collect();
        let (b, _) = batch(
            &weights,
            &schedule,
            data,
            &episodes,
            &ts,
            key,
            s,
            Draws::of(cfg),
        );
        let (loss, grads) = loss_and_grads(&weights, &b)?;
        if !loss.is_finite() {
            return Err(Error::InvalidConfig(format!(
                "the loss became {loss} at step {step}"
            )));
        }
        adam.step(&mut weights, &grads);
        last = loss;
        let done = step + 1;
        let mut line = LogLine {
            step: done,
            loss,
            val_loss: None,
            val_zero_loss: None,
        };
        if done % cfg.val_every.max(1) == 0 || done == cfg.steps {
            let (v, z) = validate(&weights, val, cfg)?;
            line.val_loss = Some(v);
            line.val_zero_loss = Some(z);
            if best.is_none_or(|(_, b)| v < b) {
                best = Some((done, v));
                out.write_beside(&files.best, &weights.encode(&files.best)?)?;
            }
        }
        log.push(line);
        if done % cfg.checkpoint_every.max(1) == 0 || done == cfg.steps {
            // The log and the weights first, the checkpoint last: a kill in between leaves the
            // previous checkpoint whole, and a resume from it rewrites the others.
            write_log(out, files, &log)?;
            out.write_beside(&files.weights, &weights.encode(&files.weights)?)?;
            let checkpoint = Checkpoint {
                step: done,
                adam,
                weights,
                train: cfg.clone(),
                data: data_print,
            };
            save_checkpoint(out, &files.optimizer, &checkpoint)?;
            (adam, weights) = (checkpoint.adam, checkpoint.weights);
        }
        on_step(done, loss);
    }
    let (val_loss, val_zero_loss) = validate(&weights, val, cfg)?;
    Ok(TrainReport {
        steps: cfg.steps,
        final_loss: last,
        val_loss,
        val_zero_loss,
        best_val: best,
        seconds: t0.elapsed().as_secs_f64(),
    })
}
