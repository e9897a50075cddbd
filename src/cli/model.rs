//! The denoiser's commands: `init` (weights), `eps` (one forward pass), `sample` (the bridge
//! sampler on a token batch) and `train` (Algorithm 1).

use super::{progress, CliResult, Replace};
use indicatif::ProgressStyle;
use std::path::{Path, PathBuf};
use unshuffle::bridge::{Denoiser, Objective, SamplerConfig, STATE};
use unshuffle::io::{npy, DirKind, Output};
use unshuffle::model::config::TrainingSet;
use unshuffle::model::pairs;
use unshuffle::model::{self, BatchDenoiser, Decoder, ModelConfig, Transformer, Weights};
use unshuffle::perception::pipeline::Record;
use unshuffle::tokens::{TokenBatch, TokenDataset, TOKEN};
use unshuffle::train::{train, RunFiles, Start, TrainConfig};
use unshuffle::Device;

#[derive(clap::Args)]
pub struct InitArgs {
    /// small (d=128, L=4, h=4) or paper (d=512, L=6, h=8).
    #[arg(long, default_value = "small")]
    config: String,
    #[arg(long, value_enum, default_value_t = Decoder::Regress)]
    decoder: Decoder,
    #[arg(long, value_enum, default_value_t = Objective::Grad)]
    objective: Objective,
    #[arg(long, default_value_t = 0)]
    seed: u64,
    #[arg(long)]
    out: PathBuf,
}

pub fn init(a: InitArgs) -> CliResult {
    let config = ModelConfig {
        decoder: a.decoder,
        objective: a.objective,
        ..ModelConfig::preset(&a.config)?
    };
    let out = Output::file(&a.out, &[])?;
    let weights = Weights::init(config, a.seed)?;
    out.write_with(|p| weights.save(p))?;
    eprintln!("wrote {}", a.out.display());
    Ok(())
}

#[derive(clap::Args)]
pub struct EpsArgs {
    #[arg(long)]
    weights: PathBuf,
    #[arg(long)]
    batch: PathBuf,
    #[arg(long)]
    t: usize,
    #[arg(long)]
    out: PathBuf,
}

pub fn eps(dev: &Device, a: EpsArgs) -> CliResult {
    let out = Output::file(&a.out, &[&a.weights, &a.batch])?;
    let weights = Weights::load(&a.weights)?;
    let batch = TokenBatch::read(&a.batch)?;
    let model = Transformer::new(dev, &weights)?;
    let denoiser = BatchDenoiser::new(dev, &model, &batch, 1)?;
    let (b, nq) = (batch.episodes, batch.query_tokens);
    let x_t = dev.upload(&batch.x_big_t(), &[b, 1, nq, STATE])?;
    let eps = denoiser.predict(dev, &x_t, a.t)?;
    let eps = dev.to_vec(&eps)?;
    out.write_with(|p| npy::write(p, &[b, nq, STATE], &eps))?;
    eprintln!("wrote {} on {}", a.out.display(), dev.describe());
    Ok(())
}

#[derive(clap::Args)]
pub struct SampleArgs {
    #[arg(long)]
    weights: PathBuf,
    #[arg(long)]
    batch: PathBuf,
    #[arg(long, default_value_t = 200)]
    sample_steps: usize,
    #[arg(long, default_value_t = 1.0)]
    eta: f64,
    #[arg(long, default_value_t = 16)]
    chains: usize,
    #[arg(long, default_value_t = 0)]
    seed: u64,
    /// Directory for x0.npy, x0_mean.npy, spread.npy (and assign.npy for the pointer decoder).
    #[arg(long)]
    out: PathBuf,
    #[command(flatten)]
    replace: Replace,
}

pub fn sample(dev: &Device, a: SampleArgs) -> CliResult {
    let out = Output::dir(
        &a.out,
        DirKind::Samples,
        &[&a.weights, &a.batch],
        a.replace.force,
    )?;
    let weights = Weights::load(&a.weights)?;
    let batch = TokenBatch::read(&a.batch)?;
    let model = Transformer::new(dev, &weights)?;
    let config = SamplerConfig {
        sample_steps: a.sample_steps,
        eta: a.eta,
        chains: a.chains,
        seed: a.seed,
    };
    config.validate()?;
    // The arrays are encoded once more when written: x0 is the largest.
    let x0_bytes = (batch.episodes * a.chains * batch.query_tokens * STATE * 4) as u64;
    unshuffle::backend::memory::check(
        model::sample_memory(dev, &model, &batch, a.chains) + x0_bytes,
        &format!(
            "sample of {} episodes x {} chains",
            batch.episodes, a.chains
        ),
    )?;
    let bar = progress(batch.episodes as u64, "episodes");
    let t0 = std::time::Instant::now();
    let result = model::sample_batch(dev, &model, &batch, config, 0, &mut |done| {
        bar.set_position(done as u64)
    })?;
    bar.finish_and_clear();
    let (b, c, nq) = (batch.episodes, a.chains, batch.query_tokens);
    // Written whole: a previous run's assign.npy (another decoder) never stays beside these.
    out.write_dir(|out| {
        npy::write(&out.join("x0.npy"), &[b, c, nq, STATE], &result.x0)?;
        npy::write(&out.join("x0_mean.npy"), &[b, nq, STATE], &result.mean)?;
        npy::write(&out.join("spread.npy"), &[b, nq], &result.spread)?;
        match &result.assignment {
            Some(p) => npy::write(
                &out.join("assign.npy"),
                &[b, nq, batch.context_tokens + 1],
                p,
            ),
            None => Ok(()),
        }
    })?;
    let secs = t0.elapsed().as_secs_f64();
    eprintln!(
        "{b} episodes x {c} chains x {} steps in {secs:.2} s on {} ({:.0} chain-steps/s); wrote {}",
        a.sample_steps,
        dev.describe(),
        (b * c * a.sample_steps) as f64 / secs,
        a.out.display()
    );
    Ok(())
}

#[derive(clap::Args)]
pub struct TrainArgs {
    /// The training token set; given more than once, their mixture (each set's episodes
    /// once, an episode of several conditions once in each): sets of one perception's tokens
    /// (settings alike but for depth noise and registration), recorded in the weights.
    #[arg(long, required = true)]
    data: Vec<PathBuf>,
    #[arg(long)]
    val: PathBuf,
    #[arg(long, default_value = "small")]
    config: String,
    #[arg(long, value_enum, default_value_t = Decoder::Regress)]
    decoder: Decoder,
    #[arg(long, value_enum, default_value_t = Objective::Grad)]
    objective: Objective,
    #[arg(long, default_value_t = 1000)]
    steps: u64,
    #[arg(long, default_value_t = 0)]
    seed: u64,
    /// Episodes per step.
    #[arg(long, default_value_t = 64)]
    batch: usize,
    #[arg(long, default_value_t = 1e-3)]
    lr: f64,
    /// Standard deviation of the jitter of input means, token units.
    #[arg(long, default_value_t = 0.005)]
    augment_sigma: f64,
    /// Weight of the pairing loss: cross-entropy of the pointer decoder's assignment
    /// probabilities against each query's stored partner (stay when it has none), added to
    /// the bridge objective; 0 leaves it out.
    #[arg(long, default_value_t = 0.0)]
    pairing_loss: f64,
    /// Scale of the augmentation of the other token slots: each axis's extent (5%), ln pi
    /// (0.1), colour (0.02 a channel) and count (10%) at 1; 0 leaves them as perceived.
    #[arg(long, default_value_t = 0.0)]
    augment_slots: f64,
    /// Share of real queries whose bridge is drawn toward a wrong end (another context token
    /// or staying) in the upper half of the steps, the target still their partner.
    #[arg(long, default_value_t = 0.0)]
    wrong_share: f64,
    #[arg(long, default_value_t = 500)]
    checkpoint_every: u64,
    #[arg(long, default_value_t = 100)]
    val_every: u64,
    /// The weights file; the optimiser checkpoint and the loss curve (.loss.jsonl,
    /// .loss.png) go beside it.
    #[arg(long)]
    out: PathBuf,
    /// Continue the run in --out from its last checkpoint, bit for bit (refused when the
    /// checkpoint's model, seed, batch, lr, augmentation or data differ from these).
    #[arg(long, conflicts_with = "force")]
    resume: bool,
    /// Start a new run over the files of an existing one in --out (refused without it).
    #[arg(long)]
    force: bool,
    /// The coordinate-only ablation: anchors and features keep only the 3 mean
    /// coordinates (the token mask, recorded in the weights' metadata).
    #[arg(long)]
    coordinates_only: bool,
    /// Standardise every token slot by its mean and standard deviation over the training
    /// tokens (recorded in the weights' metadata; issue 32's item 3).
    #[arg(long)]
    standardise: bool,
    /// The pairwise bias (pointer decoder): a small MLP maps each query-context comparison
    /// (colour, extents, count, weight, distance and height differences, standardised on the
    /// training pairs) to a bias on every layer's attention logits and on the pointer scores.
    #[arg(long)]
    pair_bias: bool,
}

/// The training sets as one (`tokens::merge::mix`) and what the weights record of them: each
/// set's record when several are given or one is of a condition. Sets whose perception makes
/// other tokens than the first's are refused, naming the settings that differ.
fn training_data(dirs: &[PathBuf]) -> unshuffle::Result<(TokenDataset, Vec<TrainingSet>)> {
    let parts = dirs
        .iter()
        .map(|d| Ok((d.clone(), TokenDataset::read(d)?)))
        .collect::<unshuffle::Result<Vec<_>>>()?;
    let perception = |p: &TokenDataset| p.batch.meta.as_ref().and_then(|m| m.perception.clone());
    let record = |d: &Path, p: &TokenDataset| {
        Record::from_json(perception(p).as_ref(), &d.join("meta.json"))
    };
    let first = record(&parts[0].0, &parts[0].1)?;
    for (d, p) in &parts[1..] {
        let r = record(d, p)?;
        if !r.settings.same_tokens(&first.settings) {
            return Err(unshuffle::Error::Format {
                path: d.join("meta.json"),
                msg: format!(
                    "perceived with other settings than {} ({}): one model trains on one \
                     perception's tokens",
                    parts[0].0.display(),
                    r.settings.differences(&first.settings).join(", ")
                ),
            });
        }
    }
    let sets: Vec<TrainingSet> = parts
        .iter()
        .map(|(d, p)| TrainingSet {
            path: d.display().to_string(),
            episodes: p.batch.episodes,
            condition: p
                .batch
                .meta
                .as_ref()
                .and_then(|m| m.condition.clone())
                .unwrap_or_else(|| "clean".into()),
            perception: perception(p),
        })
        .collect();
    if parts.len() == 1 {
        let clean = sets[0].condition == "clean";
        let one = parts.into_iter().next().expect("one set").1;
        return Ok((one, if clean { Vec::new() } else { sets }));
    }
    Ok((unshuffle::tokens::merge::mix(&parts)?, sets))
}

pub fn train_model(a: TrainArgs) -> CliResult {
    let (data, training_sets) = training_data(&a.data)?;
    let val = TokenDataset::read(&a.val)?;
    // The weights record the perception settings of their training tokens.
    let mut model = ModelConfig {
        decoder: a.decoder,
        objective: a.objective,
        perception: data.batch.meta.as_ref().and_then(|m| m.perception.clone()),
        training_sets,
        ..ModelConfig::preset(&a.config)?
    };
    if a.coordinates_only {
        if a.pair_bias {
            return Err(unshuffle::Error::InvalidConfig(
                "--pair-bias compares colours and extents, which --coordinates-only hides".into(),
            )
            .into());
        }
        model.token_mask = (0..TOKEN)
            .map(|s| matches!(s, 0..=2 | 10..=12) as u8)
            .collect();
    }
    if a.standardise {
        model.standardise = Some(pairs::token_standardisation(&data.batch, &model.token_mask));
    }
    if a.pair_bias {
        let s_p = data
            .batch
            .meta
            .as_ref()
            .map_or(model.position_scale, |m| m.position_scale);
        let rows = pairs::real_comparisons(&data.batch, s_p);
        model.pair_bias = Some(pairs::PairBias {
            features: pairs::Affine::fit(&rows, pairs::PAIR_FEATURES),
        });
    }
    let cfg = TrainConfig {
        steps: a.steps,
        batch: a.batch,
        lr: a.lr,
        seed: a.seed,
        augment_sigma: a.augment_sigma,
        checkpoint_every: a.checkpoint_every,
        val_every: a.val_every,
        pairing: a.pairing_loss,
        augment_slots: a.augment_slots,
        wrong_share: a.wrong_share,
        ..TrainConfig::default()
    };
    let bar = progress(a.steps, "steps");
    bar.set_style(
        ProgressStyle::with_template("{bar:40} {pos}/{len} steps {per_sec} eta {eta} {msg}")
            .expect("progress template"),
    );
    let files = RunFiles {
        inputs: [&a.data[..], std::slice::from_ref(&a.val)].concat(),
        ..RunFiles::beside(&a.out)
    };
    let report = train(
        Weights::init(model, a.seed)?,
        &data,
        &val,
        &cfg,
        &files,
        if a.resume {
            Start::Resume
        } else if a.force {
            Start::Overwrite
        } else {
            Start::New
        },
        &mut |step, loss| {
            bar.set_position(step);
            bar.set_message(format!("loss {loss:.4}"));
        },
    )?;
    bar.finish_and_clear();
    eprintln!(
        "{} steps in {:.0} s: train loss {:.4}, val loss {:.4} (predicting zero: {:.4}); wrote {}",
        report.steps,
        report.seconds,
        report.final_loss,
        report.val_loss,
        report.val_zero_loss,
        a.out.display()
    );
    if let Some((step, v)) = report.best_val {
        eprintln!(
            "lowest val loss {v:.4} at step {step}: {}",
            files.best.display()
        );
    }
    Ok(())
}
