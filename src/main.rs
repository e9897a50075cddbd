//! The `unshuffle` command line: a thin layer over the library.

use clap::{Parser, Subcommand};
use indicatif::{ProgressBar, ProgressStyle};
use std::path::PathBuf;
use std::process::ExitCode;
use unshuffle::bench::{chains, kernels};
use unshuffle::bridge::{MtType, Objective, SamplerConfig, Schedule, ScheduleConfig};
use unshuffle::eval::plan::{Placement, PlanParams};
use unshuffle::eval::run::GeometryCost;
use unshuffle::io::{
    npy,
    tokens::{TokenBatch, TokenDataset, TOKEN},
};
use unshuffle::model::{self, BatchDenoiser, Decoder, ModelConfig, Transformer, Weights};
use unshuffle::perception::difference::{DiffParams, Rule};
use unshuffle::perception::gmm::{EmBatch, EmParams};
use unshuffle::perception::pipeline::{perceive, tokens, Settings};
use unshuffle::sim::episode::{
    Episode, Intrinsics, Observation, PoseNoise, Split, Stage, Stats, EPISODES_PER_LAYOUT,
};
use unshuffle::sim::frames::{render_stage, stage_frames};
use unshuffle::train::{train, RunFiles, TrainConfig};
use unshuffle::{gpu, BackendKind, Device};

#[derive(Parser)]
#[command(
    name = "unshuffle",
    version,
    about = "Visual room rearrangement by Brownian-bridge diffusion"
)]
struct Cli {
    /// Backend: auto (a hardware GPU if there is one, else cpu), gpu, fallback (software
    /// adapter), cpu (native).
    #[arg(long, global = true, env = "UNSHUFFLE_BACKEND", default_value = "auto")]
    backend: BackendKind,
    /// Pick the hardware adapter whose name contains this text.
    #[arg(long, global = true)]
    adapter: Option<String>,
    #[command(subcommand)]
    command: Command,
}

/// Perception settings (SPEC section 4 defaults).
#[derive(clap::Args, Clone, Debug)]
struct PerceptionArgs {
    /// Voxel edge for differencing (v1) and clustering, metres.
    #[arg(long, default_value_t = DiffParams::default().voxel)]
    voxel: f32,
    /// How much farther the other stage must have seen through a point, metres (v2: at zero
    /// range, and the half-width of "the same place").
    #[arg(long, default_value_t = DiffParams::default().margin)]
    margin: f32,
    /// Differencing rule: v1 (voxel neighbourhood and free space) or v2 (projection into the
    /// other stage's frames: free space, or the same place in another colour).
    #[arg(long, value_enum, default_value_t = DiffParams::default().rule)]
    rule: Rule,
    /// v2: the margin grows by this much per metre of range.
    #[arg(long, default_value_t = DiffParams::default().margin_per_metre)]
    margin_per_metre: f32,
    /// v2: rgb distance (0..1 a channel) from which the same place counts as changed.
    #[arg(long, default_value_t = DiffParams::default().colour)]
    colour: f32,
    /// Neighbouring changed voxels whose mean chromaticities differ by more than this stay in
    /// different components (0: connectivity alone).
    #[arg(long, default_value_t = Settings::default().split_chroma)]
    split_chroma: f32,
    /// Components with fewer points are noise.
    #[arg(long, default_value_t = Settings::default().min_points)]
    min_points: usize,
    /// Gaussian depth noise added to the frames, metres (the paper's test uses 0.01); v2's
    /// margins grow by three of it.
    #[arg(long, default_value_t = 0.0)]
    depth_noise: f64,
}

impl PerceptionArgs {
    fn settings(&self) -> Settings {
        Settings {
            diff: DiffParams {
                voxel: self.voxel,
                margin: self.margin,
                rule: self.rule,
                margin_per_metre: self.margin_per_metre,
                depth_noise: self.depth_noise as f32,
                colour: self.colour,
            },
            min_points: self.min_points,
            em: EmParams::default(),
            split_chroma: self.split_chroma,
        }
    }
}

#[derive(clap::Args, Clone, Debug)]
struct EvalArgs {
    /// A directory of episode directories.
    #[arg(long)]
    episodes: PathBuf,
    /// Diffusion models (one table row each); the first also serves the embedding and oracle
    /// rows.
    #[arg(long = "weights")]
    weights: Vec<PathBuf>,
    /// Methods (repeatable); default all.
    #[arg(long = "method", value_enum)]
    methods: Vec<unshuffle::eval::run::Method>,
    /// Sampling steps S (repeatable: the step sweep, a diffusion row each; the oracle row uses
    /// the first).
    #[arg(long = "sample-steps", default_values_t = [200])]
    sample_steps: Vec<usize>,
    #[arg(long, default_value_t = 16)]
    chains: usize,
    #[arg(long, default_value_t = 0)]
    seed: u64,
    /// At most this many episodes (in name order).
    #[arg(long)]
    limit: Option<usize>,
    #[command(flatten)]
    perception: PerceptionArgs,
    /// Moves shorter than this are not made, metres (repeatable: a sweep, one row each).
    #[arg(long = "move-threshold", default_values_t = [PlanParams::default().move_threshold])]
    move_threshold: Vec<f64>,
    /// Predictions less confident than this (share of chains agreeing) are not acted on
    /// (repeatable: a sweep).
    #[arg(long = "min-confidence", default_values_t = [PlanParams::default().min_confidence])]
    min_confidence: Vec<f64>,
    /// How a moved object is placed (repeatable: a comparison, one row each): `aligned` moves
    /// its box by the motion that aligns its two components' points (SPEC's rule where they do
    /// not align), `mean` by SPEC's rule alone (box centre at the partner's mean).
    #[arg(long = "placement", value_enum, default_values_t = [PlanParams::default().placement])]
    placement: Vec<Placement>,
    #[arg(long, default_value_t = PlanParams::default().pick_radius)]
    pick_radius: f64,
    /// The geometry + colour baseline's cost weights RGB,SHAPE,COUNT,STAY (repeatable: a sweep).
    #[arg(long = "geometry-cost", default_values_t = [GeometryCost::default()])]
    geometry_cost: Vec<GeometryCost>,
    /// Episodes per perception batch.
    #[arg(long, default_value_t = 64)]
    batch: usize,
    /// Read perception's tokens for these episodes from here (`unshuffle perceive` output)
    /// instead of perceiving again; the perception options are then ignored.
    #[arg(long)]
    tokens: Option<PathBuf>,
    /// Evaluate (with a warning) a model whose training tokens were perceived with other
    /// settings than these episodes are; refused without it.
    #[arg(long)]
    allow_settings_mismatch: bool,
    /// Write one JSON per episode and method here.
    #[arg(long)]
    dump: Option<PathBuf>,
    #[arg(long)]
    json: bool,
}

#[derive(Subcommand)]
enum Command {
    /// Backends and adapters found on this machine.
    Info {
        #[arg(long)]
        json: bool,
    },
    /// The bridge schedule (SPEC section 7): m_t, var_t and the sampler's step list.
    Schedule {
        #[arg(long, default_value_t = 1000)]
        timesteps: usize,
        #[arg(long, default_value_t = 200)]
        sample_steps: usize,
        #[arg(long, value_enum, default_value_t = MtType::Linear)]
        mt: MtType,
        #[arg(long, default_value_t = 1.0)]
        max_var: f64,
        /// Print JSON ({"m", "var", "steps"}) instead of a summary.
        #[arg(long)]
        json: bool,
    },
    /// Randomly initialised weights (PyTorch's default initialisation scheme).
    Init {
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
    },
    /// The network output eps_theta [B,Nq,10] for a token batch at integer step t.
    Eps {
        #[arg(long)]
        weights: PathBuf,
        #[arg(long)]
        batch: PathBuf,
        #[arg(long)]
        t: usize,
        #[arg(long)]
        out: PathBuf,
    },
    /// Runs the bridge sampler on a token batch: C chains per episode, S steps.
    Sample {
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
    },
    /// Trains eps_theta on a token data set (Algorithm 1) on the native backend.
    Train {
        #[arg(long)]
        data: PathBuf,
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
        #[arg(long, default_value_t = 500)]
        checkpoint_every: u64,
        #[arg(long, default_value_t = 100)]
        val_every: u64,
        /// The weights file; the optimiser checkpoint and the loss curve (.loss.jsonl,
        /// .loss.png) go beside it.
        #[arg(long)]
        out: PathBuf,
        /// Continue the run in --out from its last checkpoint, bit for bit.
        #[arg(long)]
        resume: bool,
        /// The coordinate-only ablation: anchors and features keep only the 3 mean
        /// coordinates (the token mask, recorded in the weights' metadata).
        #[arg(long)]
        coordinates_only: bool,
    },
    /// Generates a split of the synthetic rearrangement benchmark: one directory per episode
    /// with its episode.json (frames are rendered on demand from it).
    Gen {
        #[arg(long, value_enum)]
        split: Split,
        /// The multi-room house set (2-4 rooms with doors) instead of single rooms.
        #[arg(long)]
        houses: bool,
        /// At most this many episodes (layouts in turn, then episodes within each layout).
        #[arg(long)]
        episodes: Option<usize>,
        /// Also render and write every episode's frames (walkthrough/ and unshuffle/ with
        /// depth, rgb, ids and poses .npy): about 70 MB an episode at 224x224.
        #[arg(long)]
        frames: bool,
        /// Print statistics of the generated episodes. The share of moved objects seen in
        /// both stages needs their frames: it is measured on every episode with --frames,
        /// else on the first --visibility-sample episodes (rendered, not written).
        #[arg(long)]
        stats: bool,
        #[arg(long, default_value_t = 200)]
        visibility_sample: usize,
        /// An exploration budget: the first N frames of each stage's coverage trajectory
        /// (recorded in episode.json; at most 64, the default).
        #[arg(long, default_value_t = unshuffle::sim::frames::MAX_FRAMES)]
        frames_per_stage: usize,
        /// Camera pose noise given to perception (not to the renderer), recorded in
        /// episode.json: standard deviations POSITION_M,YAW_DEG,HORIZON_DEG.
        #[arg(long, value_name = "POS,YAW,HORIZON")]
        pose_noise: Option<PoseNoise>,
        #[arg(long)]
        json: bool,
        #[arg(long)]
        out: PathBuf,
    },
    /// Draws an episode's room from above: receptacles, objects, the moved objects' goal
    /// (green) and shuffled (red) poses with arrows to where they belong.
    Show {
        /// An episode directory or its episode.json.
        episode: PathBuf,
        /// Instead of the view from above, frame N of the exploration trajectory (rgb).
        #[arg(long)]
        frame: Option<usize>,
        #[arg(long, value_enum, default_value_t = Stage::Walkthrough)]
        stage: Stage,
        #[arg(long)]
        out: PathBuf,
    },
    /// Writes an episode stage's fused point cloud as binary PLY (frames read from the
    /// episode directory, or rendered from its episode.json).
    ExportPly {
        episode: PathBuf,
        #[arg(long, value_enum, default_value_t = Stage::Walkthrough)]
        stage: Stage,
        #[arg(long)]
        out: PathBuf,
    },
    /// Perception: fuses, differences and clusters each episode's two stages, fits their
    /// Gaussian mixtures in batches and writes the token data set of SPEC sections 5 and 9.
    Perceive {
        /// A directory of episode directories (`unshuffle gen` output).
        #[arg(long)]
        episodes: PathBuf,
        /// At most this many episodes (in name order).
        #[arg(long)]
        limit: Option<usize>,
        #[arg(long)]
        out: PathBuf,
        #[command(flatten)]
        perception: PerceptionArgs,
        /// Episodes per EM batch.
        #[arg(long, default_value_t = 64)]
        batch: usize,
        #[arg(long)]
        json: bool,
    },
    /// Batched EM on a directory of points.npy [P,3] f32, scene.npy [P] u32 (sorted),
    /// labels.npy [P] u32 (initial component within its scene).
    FitGmm {
        #[arg(long)]
        input: PathBuf,
        #[arg(long)]
        out: PathBuf,
        #[arg(long, default_value_t = EmParams::default().reg_covar)]
        reg_covar: f64,
        #[arg(long, default_value_t = EmParams::default().tol)]
        tol: f64,
        #[arg(long, default_value_t = EmParams::default().max_iter)]
        max_iter: usize,
    },
    /// Rearranges every episode with each method and prints the RoomR metrics table.
    Eval {
        #[command(flatten)]
        eval: EvalArgs,
    },
    /// The main job: `eval` on the shipped test subset (data/episodes) with the shipped models.
    Run {
        #[arg(long, default_value = "data")]
        data: PathBuf,
        #[arg(long)]
        json: bool,
    },
    /// Benchmarks.
    Bench {
        #[command(subcommand)]
        what: Bench,
    },
}

#[derive(Subcommand)]
enum Bench {
    /// Every tensor op at the model's shapes: median time, GFLOP/s, GB/s, share of peak.
    Kernels {
        /// Scenes per batch (repeatable); default 64, 1024, 4096 (64 on the software adapter).
        #[arg(long = "batch")]
        batches: Vec<usize>,
        /// Measure each case for at least this many seconds.
        #[arg(long, default_value_t = 0.5)]
        min_seconds: f64,
        /// Only ops whose name contains this (repeatable), e.g. `--op linear`.
        #[arg(long = "op")]
        ops: Vec<String>,
        #[arg(long)]
        json: bool,
    },
    /// Chain-steps per second of the sampler (transformer + step kernel) for 64, 1024 and 8192
    /// chains, small and paper configs, with the share of time in each part.
    Chains {
        /// Total chains (repeatable); default 64, 1024, 8192.
        #[arg(long = "chains")]
        chains: Vec<usize>,
        /// Time each case over at least this many seconds of steps.
        #[arg(long, default_value_t = 2.0)]
        min_seconds: f64,
        #[arg(long)]
        json: bool,
    },
    /// Perception: fusion and differencing points/s over whole episodes, EM point-iterations/s
    /// for batches of scenes.
    Perception {
        /// Episodes to time differencing over (the median is reported).
        #[arg(long, default_value_t = 3)]
        episodes: usize,
        /// EM batch sizes in scenes (repeatable); default 1, 64, 1024.
        #[arg(long = "scenes")]
        scenes: Vec<usize>,
        #[arg(long)]
        json: bool,
    },
    /// The renderer: rays per second over whole exploration trajectories of validation episodes.
    Render {
        /// Episodes to render (both stages, the whole trajectory each).
        #[arg(long, default_value_t = 4)]
        episodes: usize,
        #[arg(long, default_value_t = 224)]
        resolution: u32,
    },
    /// One training step (forward, backward, Adam) on the native backend: ms, GFLOP/s, % peak.
    Train {
        /// small or paper (repeatable); default small.
        #[arg(long = "config")]
        configs: Vec<String>,
        #[arg(long, default_value_t = 64)]
        batch: usize,
        #[arg(long, default_value_t = 3.0)]
        min_seconds: f64,
        #[arg(long)]
        json: bool,
    },
}

fn main() -> ExitCode {
    let cli = Cli::parse();
    match run(cli) {
        Ok(()) => ExitCode::SUCCESS,
        Err(e) => {
            eprintln!("error: {e}");
            ExitCode::FAILURE
        }
    }
}

type CliResult = Result<(), Box<dyn std::error::Error>>;

fn run(cli: Cli) -> CliResult {
    let open = || Device::open(cli.backend, cli.adapter.as_deref());
    match cli.command {
        Command::Info { json } => info(cli.backend, cli.adapter.as_deref(), json),
        Command::Schedule {
            timesteps,
            sample_steps,
            mt,
            max_var,
            json,
        } => schedule(
            ScheduleConfig {
                timesteps,
                mt,
                max_var,
            },
            sample_steps,
            json,
        ),
        Command::Init {
            config,
            decoder,
            objective,
            seed,
            out,
        } => {
            let config = ModelConfig {
                decoder,
                objective,
                ..ModelConfig::preset(&config)?
            };
            Weights::init(config, seed)?.save(&out)?;
            eprintln!("wrote {}", out.display());
            Ok(())
        }
        Command::Eps {
            weights,
            batch,
            t,
            out,
        } => {
            let dev = open()?;
            let weights = Weights::load(&weights)?;
            let batch = TokenBatch::read(&batch)?;
            let model = Transformer::new(&dev, &weights)?;
            let denoiser = BatchDenoiser::new(&dev, &model, &batch, 1)?;
            let (b, nq) = (batch.episodes, batch.query_tokens);
            let x_t = dev.upload(&batch.x_big_t(), &[b, 1, nq, 10])?;
            let eps = unshuffle::bridge::Denoiser::predict(&denoiser, &dev, &x_t, t)?;
            npy::write(&out, &[b, nq, 10], &dev.to_vec(&eps)?)?;
            eprintln!("wrote {} on {}", out.display(), dev.describe());
            Ok(())
        }
        Command::Sample {
            weights,
            batch,
            sample_steps,
            eta,
            chains,
            seed,
            out,
        } => {
            let dev = open()?;
            let weights = Weights::load(&weights)?;
            let batch = TokenBatch::read(&batch)?;
            let model = Transformer::new(&dev, &weights)?;
            let config = SamplerConfig {
                sample_steps,
                eta,
                chains,
                seed,
            };
            let bar = progress(batch.episodes as u64, "episodes");
            let t0 = std::time::Instant::now();
            let result = model::sample_batch(&dev, &model, &batch, config, 0, &mut |done| {
                bar.set_position(done as u64)
            })?;
            bar.finish_and_clear();
            let (b, c, nq) = (batch.episodes, chains, batch.query_tokens);
            npy::write(&out.join("x0.npy"), &[b, c, nq, 10], &result.x0)?;
            npy::write(&out.join("x0_mean.npy"), &[b, nq, 10], &result.mean)?;
            npy::write(&out.join("spread.npy"), &[b, nq], &result.spread)?;
            if let Some(p) = &result.assignment {
                npy::write(
                    &out.join("assign.npy"),
                    &[b, nq, batch.context_tokens + 1],
                    p,
                )?;
            }
            let secs = t0.elapsed().as_secs_f64();
            eprintln!(
                "{b} episodes x {c} chains x {sample_steps} steps in {secs:.2} s on {} ({:.0} chain-steps/s); wrote {}",
                dev.describe(),
                (b * c * sample_steps) as f64 / secs,
                out.display()
            );
            Ok(())
        }
        Command::Train {
            data,
            val,
            config,
            decoder,
            objective,
            steps,
            seed,
            batch,
            lr,
            augment_sigma,
            checkpoint_every,
            val_every,
            out,
            resume,
            coordinates_only,
        } => {
            let data = TokenDataset::read(&data)?;
            let val = TokenDataset::read(&val)?;
            // The weights record the perception settings of their training tokens.
            let mut model = ModelConfig {
                decoder,
                objective,
                perception: data.batch.meta.as_ref().and_then(|m| m.perception.clone()),
                ..ModelConfig::preset(&config)?
            };
            if coordinates_only {
                model.token_mask = (0..TOKEN)
                    .map(|s| matches!(s, 0..=2 | 10..=12) as u8)
                    .collect();
            }
            let cfg = TrainConfig {
                steps,
                batch,
                lr,
                seed,
                augment_sigma,
                checkpoint_every,
                val_every,
                ..TrainConfig::default()
            };
            let bar = progress(steps, "steps");
            bar.set_style(
                ProgressStyle::with_template(
                    "{bar:40} {pos}/{len} steps {per_sec} eta {eta} {msg}",
                )
                .expect("progress template"),
            );
            let report = train(
                Weights::init(model, seed)?,
                &data,
                &val,
                &cfg,
                &RunFiles::beside(&out),
                resume,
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
                out.display()
            );
            if let Some((step, v)) = report.best_val {
                eprintln!(
                    "lowest val loss {v:.4} at step {step}: {}",
                    RunFiles::beside(&out).best.display()
                );
            }
            Ok(())
        }
        Command::Gen {
            split,
            houses,
            episodes,
            frames,
            stats,
            visibility_sample,
            frames_per_stage,
            pose_noise,
            json,
            out,
        } => {
            if !(1..=unshuffle::sim::frames::MAX_FRAMES).contains(&frames_per_stage) {
                return Err(unshuffle::Error::InvalidConfig(format!(
                    "--frames-per-stage {frames_per_stage}: must be 1 to {}",
                    unshuffle::sim::frames::MAX_FRAMES
                ))
                .into());
            }
            let observation = Observation {
                frames_per_stage,
                pose_noise: pose_noise.unwrap_or_default(),
            };
            let total = split.layouts() * EPISODES_PER_LAYOUT;
            let n = episodes.unwrap_or(total).min(total);
            let bar = progress(n as u64, "episodes");
            let intrinsics = Intrinsics::with_fov(224, 224, 90.0);
            let t0 = std::time::Instant::now();
            // Layouts in turn first, so a small --episodes still covers many rooms.
            let mut visible = Vec::new();
            let made: Vec<Episode> = (0..n)
                .map(|i| {
                    let mut e = Episode::generate(
                        split,
                        i % split.layouts(),
                        i / split.layouts(),
                        houses,
                        intrinsics,
                    );
                    e.observation = observation;
                    let dir = out.join(&e.id);
                    e.write(&dir)?;
                    let measure = stats && (frames || i < visibility_sample);
                    if frames || measure {
                        let order = [Stage::Walkthrough, Stage::Unshuffle];
                        let stages = order.map(|stage| render_stage(&e, stage, 0.0));
                        if measure {
                            let [w, u] = stages.each_ref().map(|f| f.pixel_counts(e.objects.len()));
                            let changed: Vec<usize> = e.changed().collect();
                            visible.push(e.seen_in_both(&changed, [&w, &u]));
                        }
                        if frames {
                            for (f, stage) in stages.iter().zip(order) {
                                f.write(&dir.join(stage.dir_name()))?;
                            }
                        }
                    }
                    bar.inc(1);
                    Ok(e)
                })
                .collect::<Result<_, unshuffle::Error>>()?;
            bar.finish_and_clear();
            let secs = t0.elapsed().as_secs_f64();
            eprintln!(
                "{n} episodes in {secs:.2} s ({:.0} episodes/s); wrote {}",
                n as f64 / secs,
                out.display()
            );
            if stats {
                let s = Stats::of(&made, &visible);
                let rows = s.rows(houses);
                if json {
                    let out = serde_json::json!({ "stats": s, "rows": rows });
                    println!("{}", serde_json::to_string_pretty(&out)?);
                } else {
                    println!(
                        "{} episodes; changes per episode 1..5: {:?}; openables per room {:.1}; moves on the same receptacle {:.1}%; visibility measured on {} episodes (>= {} pixels in each stage)",
                        s.episodes,
                        s.changes_histogram,
                        s.openables_mean,
                        100.0 * s.same_receptacle_share,
                        s.visibility_episodes,
                        unshuffle::sim::frames::VISIBLE_PIXELS
                    );
                    println!(
                        "{:<48} {:>8}  {:<20} {:<14}",
                        "statistic", "ours", "RoomR val / test", "band"
                    );
                    for r in rows {
                        let band = match (r.band, r.within) {
                            (Some([lo, hi]), Some(ok)) => {
                                format!("{lo}-{hi} {}", if ok { "ok" } else { "OUT" })
                            }
                            _ => "-".into(),
                        };
                        println!(
                            "{:<48} {:>8.3}  {:<20} {:<14}",
                            r.statistic, r.ours, r.roomr, band
                        );
                    }
                }
            }
            Ok(())
        }
        Command::Show {
            episode,
            frame,
            stage,
            out,
        } => {
            let e = Episode::read(&episode)?;
            match frame {
                None => unshuffle::sim::topdown::draw(&e, &out)?,
                Some(i) => {
                    let cams = unshuffle::sim::explore::trajectory(&e.goal_room(), 64);
                    let cam = cams.get(i).ok_or_else(|| {
                        unshuffle::Error::InvalidConfig(format!(
                            "frame {i}: the trajectory has {} frames",
                            cams.len()
                        ))
                    })?;
                    let f =
                        unshuffle::sim::render::render(&e.stage_scene(stage), &e.intrinsics, cam);
                    f.save_rgb_png(e.intrinsics.width as usize, &out)?;
                }
            }
            eprintln!("wrote {}", out.display());
            Ok(())
        }
        Command::ExportPly {
            episode,
            stage,
            out,
        } => {
            let e = Episode::read(&episode)?;
            let dir = if episode.is_dir() {
                episode.clone()
            } else {
                episode.parent().map(PathBuf::from).unwrap_or_default()
            };
            let frames = stage_frames(&dir, &e, stage, 0.0)?;
            let cloud = unshuffle::perception::fuse::fuse(&frames, &e.intrinsics);
            cloud.write_ply(&out)?;
            eprintln!(
                "{} points from {} frames ({} pixels without depth); wrote {}",
                cloud.xyz.len(),
                frames.frames,
                cloud.skipped,
                out.display()
            );
            Ok(())
        }
        Command::Perceive {
            episodes,
            limit,
            out,
            perception,
            batch,
            json,
        } => {
            let dev = open()?;
            let mut dirs = Episode::list(&episodes)?;
            dirs.truncate(limit.unwrap_or(usize::MAX));
            let bar = progress(dirs.len() as u64, "episodes");
            let t0 = std::time::Instant::now();
            let p = perceive(
                &dev,
                &dirs,
                &perception.settings(),
                perception.depth_noise,
                batch,
                &mut || bar.inc(1),
            )?;
            bar.finish_and_clear();
            let secs = t0.elapsed().as_secs_f64();
            let mut set = tokens(&p.perceived);
            if let Some(meta) = set.batch.meta.as_mut() {
                meta.perception = Some(
                    unshuffle::perception::pipeline::Record {
                        settings: perception.settings(),
                        depth_noise: perception.depth_noise,
                    }
                    .to_json(),
                );
            }
            set.write(&out)?;
            let q = p.quality();
            if json {
                println!("{}", serde_json::to_string_pretty(&q)?);
            } else {
                println!(
                    "{} episodes on {} in {secs:.1} s ({:.2} episodes/s); wrote {}",
                    q.episodes,
                    dev.describe(),
                    q.episodes as f64 / secs,
                    out.display()
                );
                println!(
                    "components per episode: goal side {:.2}, shuffled side {:.2}; noise components {:.2}, components without a token {:.2}",
                    q.components[0], q.components[1], q.noise_components_per_episode, q.dropped_per_episode
                );
                println!(
                    "moved objects found: goal side {:.1}%, shuffled side {:.1}%, both {:.1}% (of {}); spurious components per episode {:.2}; mean error of component means {:.3} m / {:.3} m",
                    100.0 * q.recall[0], 100.0 * q.recall[1], 100.0 * q.recall_both, q.moved_objects,
                    q.spurious_per_episode, q.mean_error[0], q.mean_error[1]
                );
                println!(
                    "of the moved objects seen in both stages ({}): found on both sides {:.1}%, flat ones ({}) {:.1}%",
                    q.findable, 100.0 * q.recall_findable, q.findable_flat, 100.0 * q.recall_flat,
                );
                println!(
                    "changed openables seen in both stages ({}): openness change recognised {:.1}%; false openness actions per episode {:.2}; openables' components per episode {:.2}",
                    q.findable_openables, 100.0 * q.openness_recall,
                    q.openness_spurious_per_episode, q.openable_components_per_episode
                );
            }
            Ok(())
        }
        Command::Eval { eval } => eval_table(&open()?, &eval),
        Command::Run { data, json } => {
            let defaults = Settings::default();
            let args = EvalArgs {
                episodes: data.join("episodes"),
                weights: vec![
                    data.join("pointer.safetensors"),
                    data.join("coordinates.safetensors"),
                ],
                methods: Vec::new(),
                sample_steps: vec![200],
                chains: 16,
                seed: 0,
                limit: None,
                // The shipped models' training tokens were perceived with the defaults.
                perception: PerceptionArgs {
                    voxel: defaults.diff.voxel,
                    margin: defaults.diff.margin,
                    rule: defaults.diff.rule,
                    margin_per_metre: defaults.diff.margin_per_metre,
                    colour: defaults.diff.colour,
                    split_chroma: defaults.split_chroma,
                    min_points: defaults.min_points,
                    depth_noise: 0.0,
                },
                move_threshold: vec![PlanParams::default().move_threshold],
                min_confidence: vec![PlanParams::default().min_confidence],
                placement: vec![PlanParams::default().placement],
                pick_radius: PlanParams::default().pick_radius,
                geometry_cost: vec![GeometryCost::default()],
                batch: 64,
                tokens: None,
                allow_settings_mismatch: false,
                dump: None,
                json,
            };
            eval_table(&open()?, &args)
        }
        Command::FitGmm {
            input,
            out,
            reg_covar,
            tol,
            max_iter,
        } => fit_gmm(
            &open()?,
            &input,
            &out,
            EmParams {
                reg_covar,
                tol,
                max_iter,
            },
        ),
        Command::Bench { what } => {
            let dev = open()?;
            match what {
                Bench::Kernels {
                    batches,
                    min_seconds,
                    ops,
                    json,
                } => {
                    let opts = kernels::Options {
                        batches: (!batches.is_empty()).then_some(batches),
                        min_seconds,
                        ops,
                        ..kernels::Options::default()
                    };
                    let report = kernels::run(&dev, &opts)?;
                    print_report(json, &report, report.to_table())
                }
                Bench::Render {
                    episodes,
                    resolution,
                } => {
                    let intr = Intrinsics::with_fov(resolution, resolution, 90.0);
                    let (mut rays, mut secs) = (0usize, 0.0);
                    for i in 0..episodes {
                        let e =
                            Episode::generate(Split::Val, i % Split::Val.layouts(), 0, false, intr);
                        let cams = unshuffle::sim::explore::trajectory(&e.goal_room(), 64);
                        for stage in [Stage::Walkthrough, Stage::Unshuffle] {
                            let scene = e.stage_scene(stage);
                            let t = std::time::Instant::now();
                            for cam in &cams {
                                std::hint::black_box(unshuffle::sim::render::render(
                                    &scene, &intr, cam,
                                ));
                            }
                            secs += t.elapsed().as_secs_f64();
                            rays += cams.len() * (resolution * resolution) as usize;
                        }
                    }
                    println!(
                        "{rays} rays in {secs:.2} s: {:.1} M rays/s on {} threads ({resolution}x{resolution}, {episodes} episodes x 2 stages x 64 frames)",
                        rays as f64 / secs / 1e6,
                        rayon::current_num_threads()
                    );
                    Ok(())
                }
                Bench::Train {
                    configs,
                    batch,
                    min_seconds,
                    json,
                } => {
                    let names = if configs.is_empty() {
                        vec!["small".to_string()]
                    } else {
                        configs
                    };
                    let presets = names
                        .iter()
                        .map(|n| Ok((n.as_str(), ModelConfig::preset(n)?)))
                        .collect::<Result<Vec<_>, unshuffle::Error>>()?;
                    let report = unshuffle::bench::train::run(&presets, batch, min_seconds)?;
                    print_report(json, &report, report.to_table())
                }
                Bench::Perception {
                    episodes,
                    scenes,
                    json,
                } => {
                    let scenes = if scenes.is_empty() {
                        vec![1, 64, 1024]
                    } else {
                        scenes
                    };
                    let report = unshuffle::bench::perception::run(&dev, episodes, &scenes)?;
                    print_report(json, &report, report.to_table())
                }
                Bench::Chains {
                    chains: counts,
                    min_seconds,
                    json,
                } => {
                    let opts = chains::Options {
                        chains: if counts.is_empty() {
                            vec![64, 1024, 8192]
                        } else {
                            counts
                        },
                        min_seconds,
                        ..chains::Options::default()
                    };
                    let report = chains::run(&dev, &opts)?;
                    print_report(json, &report, report.to_table())
                }
            }
        }
    }
}

fn print_report<T: serde::Serialize>(json: bool, report: &T, table: String) -> CliResult {
    if json {
        println!("{}", serde_json::to_string_pretty(report)?);
    } else {
        println!("{table}");
    }
    Ok(())
}

/// A progress bar on stderr with rate and ETA.
/// `unshuffle eval`: the comparison table of SPEC section 8.
fn eval_table(dev: &Device, a: &EvalArgs) -> CliResult {
    use unshuffle::eval::run::{evaluate, EvalConfig, Method};
    let mut dirs = Episode::list(&a.episodes)?;
    dirs.truncate(a.limit.unwrap_or(usize::MAX));
    let models = a
        .weights
        .iter()
        .map(|p| {
            let name = p
                .file_stem()
                .map_or("model".into(), |s| s.to_string_lossy().to_string());
            Ok((name, Weights::load(p)?))
        })
        .collect::<Result<Vec<_>, unshuffle::Error>>()?;
    let methods = if a.methods.is_empty() {
        vec![
            Method::Diffusion,
            Method::Direct,
            Method::KmEmbedding,
            Method::KmGeometry,
            Method::Oracle,
        ]
    } else {
        a.methods.clone()
    };
    let cfg = EvalConfig {
        samplers: a
            .sample_steps
            .iter()
            .map(|&sample_steps| SamplerConfig {
                sample_steps,
                eta: 1.0,
                chains: a.chains,
                seed: a.seed,
            })
            .collect(),
        plans: a
            .move_threshold
            .iter()
            .flat_map(|&move_threshold| {
                a.min_confidence.iter().flat_map(move |&min_confidence| {
                    a.placement.iter().map(move |&placement| PlanParams {
                        move_threshold,
                        min_confidence,
                        pick_radius: a.pick_radius,
                        placement,
                    })
                })
            })
            .collect(),
        geometry: a.geometry_cost.clone(),
        perception: a.perception.settings(),
        depth_noise: a.perception.depth_noise,
        batch: a.batch,
        tokens: a.tokens.clone(),
        allow_settings_mismatch: a.allow_settings_mismatch,
    };
    let bar = progress(dirs.len() as u64, "episodes perceived");
    let rows = evaluate(dev, &dirs, &models, &methods, &cfg, &mut || bar.inc(1))?;
    bar.finish_and_clear();
    if let Some(dump) = &a.dump {
        for r in &rows {
            let sub = dump.join(r.method.replace([' ', '(', ')', '+', ','], "_"));
            for e in &r.episodes {
                let text = serde_json::to_string_pretty(e)?;
                unshuffle::io::write_atomic(&sub.join(format!("{}.json", e.id)), text.as_bytes())?;
            }
        }
    }
    if a.json {
        println!("{}", serde_json::to_string_pretty(&rows)?);
        return Ok(());
    }
    let steps: Vec<String> = a.sample_steps.iter().map(|s| s.to_string()).collect();
    println!(
        "{} episodes on {}, {} chains x {} steps{}",
        dirs.len(),
        dev.describe(),
        a.chains,
        steps.join("/"),
        a.tokens
            .as_ref()
            .map_or(String::new(), |t| format!(", tokens from {}", t.display()))
    );
    let ci = |e: &unshuffle::eval::metrics::Estimate, pct: f64| {
        format!("{:.1} [{:.1}, {:.1}]", pct * e.mean, pct * e.lo, pct * e.hi)
    };
    let ci3 = |e: &unshuffle::eval::metrics::Estimate| {
        format!("{:.3} [{:.3}, {:.3}]", e.mean, e.lo, e.hi)
    };
    let table: Vec<Vec<String>> = rows
        .iter()
        .map(|r| {
            vec![
                r.method.clone(),
                ci(&r.summary.success, 100.0),
                ci(&r.summary.fixed_strict, 100.0),
                ci3(&r.summary.misplaced),
                ci3(&r.summary.energy),
                format!("{:.2}", r.episodes_per_s),
                format!("{:.0}", r.latency_ms),
            ]
        })
        .collect();
    println!(
        "{}",
        unshuffle::bench::table(
            &[
                "method",
                "Success %",
                "Fixed Strict %",
                "Misplaced",
                "Energy",
                "episodes/s",
                "latency ms"
            ],
            &table
        )
    );
    if let Some((first, others)) = rows.split_first().filter(|(_, o)| !o.is_empty()) {
        let metrics = |r: &unshuffle::eval::run::MethodResult| -> Vec<_> {
            r.episodes.iter().map(|e| e.metrics).collect()
        };
        let ci_pts = |e: &unshuffle::eval::metrics::Estimate| {
            format!(
                "{:+.1} [{:+.1}, {:+.1}]",
                100.0 * e.mean,
                100.0 * e.lo,
                100.0 * e.hi
            )
        };
        let table: Vec<Vec<String>> = others
            .iter()
            .map(|r| {
                let [s, f] = unshuffle::eval::metrics::paired(&metrics(first), &metrics(r));
                vec![r.method.clone(), ci_pts(&s), ci_pts(&f)]
            })
            .collect();
        println!(
            "\npaired differences, {} minus each row, points (same episodes):\n{}",
            first.method,
            unshuffle::bench::table(&["method", "Success", "Fixed Strict"], &table)
        );
    }
    Ok(())
}

/// `unshuffle fit-gmm`: the arrays of a batch in, the mixtures out (SPEC's file names).
fn fit_gmm(dev: &Device, input: &std::path::Path, out: &std::path::Path, p: EmParams) -> CliResult {
    let points = npy::read_f32(&input.join("points.npy"), 2)?;
    let scene = npy::read::<u32>(&input.join("scene.npy"), 1)?;
    let labels = npy::read::<u32>(&input.join("labels.npy"), 1)?;
    let bad = |name: &str, msg: String| unshuffle::Error::Format {
        path: input.join(name),
        msg,
    };
    if points.shape.len() != 2 || points.shape[1] != 3 {
        Err(bad(
            "points.npy",
            format!("shape {:?}, expected [P, 3]", points.shape),
        ))?;
    }
    let n = points.shape[0];
    for (name, len) in [
        ("scene.npy", scene.data.len()),
        ("labels.npy", labels.data.len()),
    ] {
        if len != n {
            Err(bad(
                name,
                format!("{len} entries for the {n} points of points.npy"),
            ))?;
        }
    }
    if let Some(i) = scene.data.windows(2).position(|w| w[0] > w[1]) {
        Err(bad(
            "scene.npy",
            format!(
                "not sorted: entry {} is {} after {}",
                i + 1,
                scene.data[i + 1],
                scene.data[i]
            ),
        ))?;
    }
    let b = scene.data.last().map_or(0, |&s| s as usize + 1);
    let k = labels.data.iter().max().map_or(1, |&l| l as usize + 1);
    let mut offsets = vec![0usize; b + 1];
    for &s in &scene.data {
        offsets[s as usize + 1] += 1;
    }
    for s in 0..b {
        offsets[s + 1] += offsets[s];
    }
    let pts: Vec<[f32; 3]> = points.data.chunks(3).map(|c| [c[0], c[1], c[2]]).collect();
    let batch = EmBatch {
        points: &pts,
        offsets: &offsets,
        labels: &labels.data,
        k,
    };
    let t0 = std::time::Instant::now();
    let m = unshuffle::perception::gmm::fit(dev, &batch, &p)?;
    let secs = t0.elapsed().as_secs_f64();
    let f32s = |v: &mut dyn Iterator<Item = f64>| v.map(|x| x as f32).collect::<Vec<f32>>();
    npy::write(
        &out.join("weights.npy"),
        &[b, k],
        &f32s(&mut m.weights.iter().copied()),
    )?;
    npy::write(
        &out.join("means.npy"),
        &[b, k, 3],
        &f32s(&mut m.means.iter().flatten().copied()),
    )?;
    npy::write(
        &out.join("covariances.npy"),
        &[b, k, 3, 3],
        &f32s(&mut m.covariances.iter().flatten().flatten().copied()),
    )?;
    npy::write(
        &out.join("loglik.npy"),
        &[b],
        &f32s(&mut m.loglik.iter().copied()),
    )?;
    npy::write(&out.join("iterations.npy"), &[b], &m.iterations)?;
    let empty: Vec<u8> = m.empty.iter().map(|&e| e as u8).collect();
    npy::write(&out.join("empty.npy"), &[b, k], &empty)?;
    let its: u64 = m.iterations.iter().map(|&i| i as u64).sum();
    eprintln!(
        "{b} scenes, {n} points, K = {k} on {}: {:.1} iterations per scene ({} converged) in {secs:.3} s; wrote {}",
        dev.describe(),
        its as f64 / b.max(1) as f64,
        m.converged.iter().filter(|&&c| c).count(),
        out.display()
    );
    Ok(())
}

fn progress(len: u64, unit: &str) -> ProgressBar {
    let bar = ProgressBar::new(len);
    bar.set_style(
        ProgressStyle::with_template(&format!(
            "{{bar:40}} {{pos}}/{{len}} {unit} {{per_sec}} eta {{eta}}"
        ))
        .expect("progress template"),
    );
    bar
}

fn schedule(config: ScheduleConfig, sample_steps: usize, json: bool) -> CliResult {
    let schedule = Schedule::new(config)?;
    let steps = schedule.sample_steps(sample_steps)?;
    let (m, var) = (schedule.m_f32(), schedule.var_f32());
    if json {
        // A struct, not json!(): serde_json then prints each f32 in its shortest form.
        #[derive(serde::Serialize)]
        struct Out<'a> {
            m: &'a [f32],
            var: &'a [f32],
            steps: &'a [usize],
        }
        let out = Out {
            m: &m,
            var: &var,
            steps: &steps,
        };
        println!("{}", serde_json::to_string(&out)?);
    } else {
        let t = config.timesteps;
        println!(
            "T = {t}, {:?}, max_var {}: m_0 = {}, m_(T-1) = {}, max var = {}",
            config.mt,
            config.max_var,
            m[0],
            m[t - 1],
            var.iter().cloned().fold(0.0f32, f32::max)
        );
        println!("{} sampling steps: {steps:?}", steps.len());
    }
    Ok(())
}

fn info(
    kind: BackendKind,
    adapter: Option<&str>,
    json: bool,
) -> Result<(), Box<dyn std::error::Error>> {
    let adapters = gpu::enumerate_adapters();
    let selected = Device::open(kind, adapter).map(|d| d.describe());
    let cpu_threads = rayon::current_num_threads();
    if json {
        let value = serde_json::json!({
            "adapters": adapters,
            "cpu": { "threads": cpu_threads },
            "requested": kind.to_string(),
            "selected": selected.as_ref().map_err(|e| e.to_string()),
        });
        println!("{}", serde_json::to_string_pretty(&value)?);
        return Ok(());
    }
    println!("cpu: native backend, {cpu_threads} threads");
    if adapters.is_empty() {
        println!("wgpu adapters: none");
    }
    for a in &adapters {
        println!(
            "wgpu adapter: {} [{} {}] driver {} {}\n  max storage binding {} MiB, max buffer {} MiB, workgroup memory {} KiB, \
             {} invocations/workgroup, {} workgroups/dim; timestamps {}, f16 {}, subgroups {}",
            a.name,
            a.backend,
            a.device_type,
            a.driver,
            a.driver_info,
            a.max_storage_buffer_binding_size >> 20,
            a.max_buffer_size >> 20,
            a.max_compute_workgroup_storage_size >> 10,
            a.max_compute_invocations_per_workgroup,
            a.max_compute_workgroups_per_dimension,
            a.timestamp_query,
            a.shader_f16,
            a.subgroup
        );
    }
    match selected {
        Ok(d) => println!("--backend {kind}: {d}"),
        Err(e) => println!("--backend {kind}: {e}"),
    }
    Ok(())
}
