//! `unshuffle eval` (every method on a directory of episodes: the RoomR metrics table of SPEC
//! section 8) and `unshuffle run` (the main job: eval on the shipped data).

use super::perceive::PerceptionArgs;
use super::{progress, CliResult};
use std::path::PathBuf;
use unshuffle::bench::table;
use unshuffle::bridge::SamplerConfig;
use unshuffle::eval::baselines::GeometryCost;
use unshuffle::eval::metrics::{paired, Estimate};
use unshuffle::eval::run::{evaluate, EvalConfig, Method, MethodResult};
use unshuffle::model::Weights;
use unshuffle::plan::{Placement, PlanParams};
use unshuffle::sim::episode::Episode;
use unshuffle::Device;

#[derive(clap::Args, Clone, Debug)]
pub struct EvalArgs {
    /// A directory of episode directories.
    #[arg(long)]
    episodes: PathBuf,
    /// Diffusion models (one table row each); the first also serves the embedding and oracle
    /// rows.
    #[arg(long = "weights")]
    weights: Vec<PathBuf>,
    /// Methods (repeatable); default all.
    #[arg(long = "method", value_enum)]
    methods: Vec<Method>,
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

#[derive(clap::Args)]
pub struct RunArgs {
    #[arg(long, default_value = "data")]
    data: PathBuf,
    #[arg(long)]
    json: bool,
}

/// The main job: every method on the shipped episodes with the shipped models, perceived with
/// the defaults the models' training tokens were perceived with.
pub fn run(dev: &Device, a: RunArgs) -> CliResult {
    let plan = PlanParams::default();
    let args = EvalArgs {
        episodes: a.data.join("episodes"),
        weights: vec![
            a.data.join("pointer.safetensors"),
            a.data.join("coordinates.safetensors"),
        ],
        methods: Vec::new(),
        sample_steps: vec![200],
        chains: 16,
        seed: 0,
        limit: None,
        perception: PerceptionArgs::defaults(),
        move_threshold: vec![plan.move_threshold],
        min_confidence: vec![plan.min_confidence],
        placement: vec![plan.placement],
        pick_radius: plan.pick_radius,
        geometry_cost: vec![GeometryCost::default()],
        batch: 64,
        tokens: None,
        allow_settings_mismatch: false,
        dump: None,
        json: a.json,
    };
    eval(dev, &args)
}

impl EvalArgs {
    fn config(&self) -> EvalConfig {
        EvalConfig {
            samplers: self
                .sample_steps
                .iter()
                .map(|&sample_steps| SamplerConfig {
                    sample_steps,
                    eta: 1.0,
                    chains: self.chains,
                    seed: self.seed,
                })
                .collect(),
            plans: self
                .move_threshold
                .iter()
                .flat_map(|&move_threshold| {
                    self.min_confidence.iter().flat_map(move |&min_confidence| {
                        self.placement.iter().map(move |&placement| PlanParams {
                            move_threshold,
                            min_confidence,
                            pick_radius: self.pick_radius,
                            placement,
                        })
                    })
                })
                .collect(),
            geometry: self.geometry_cost.clone(),
            perception: self.perception.settings(),
            depth_noise: self.perception.depth_noise,
            batch: self.batch,
            tokens: self.tokens.clone(),
            allow_settings_mismatch: self.allow_settings_mismatch,
        }
    }
}

/// `unshuffle eval`: the comparison table of SPEC section 8.
pub fn eval(dev: &Device, a: &EvalArgs) -> CliResult {
    if a.limit == Some(0) {
        return Err("--limit 0: nothing to evaluate".into());
    }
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
    let bar = progress(dirs.len() as u64, "episodes perceived");
    let rows = evaluate(dev, &dirs, &models, &methods, &a.config(), &mut || {
        bar.inc(1)
    })?;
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
    println!("{}", metrics_table(&rows));
    if let Some(diffs) = paired_table(&rows) {
        println!("\n{diffs}");
    }
    Ok(())
}

/// Every row's metrics with their 95% intervals, and its speed.
fn metrics_table(rows: &[MethodResult]) -> String {
    let ci = |e: &Estimate, pct: f64| {
        format!("{:.1} [{:.1}, {:.1}]", pct * e.mean, pct * e.lo, pct * e.hi)
    };
    let ci3 = |e: &Estimate| format!("{:.3} [{:.3}, {:.3}]", e.mean, e.lo, e.hi);
    let cells: Vec<Vec<String>> = rows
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
    let header = [
        "method",
        "Success %",
        "Fixed Strict %",
        "Misplaced",
        "Energy",
        "episodes/s",
        "latency ms",
    ];
    table(&header, &cells)
}

/// The first row minus each other row on the same episodes (paired bootstrap intervals).
fn paired_table(rows: &[MethodResult]) -> Option<String> {
    let (first, others) = rows.split_first().filter(|(_, o)| !o.is_empty())?;
    let metrics = |r: &MethodResult| -> Vec<_> { r.episodes.iter().map(|e| e.metrics).collect() };
    let ci_pts = |e: &Estimate| {
        format!(
            "{:+.1} [{:+.1}, {:+.1}]",
            100.0 * e.mean,
            100.0 * e.lo,
            100.0 * e.hi
        )
    };
    let cells: Vec<Vec<String>> = others
        .iter()
        .map(|r| {
            let [s, f] = paired(&metrics(first), &metrics(r));
            vec![r.method.clone(), ci_pts(&s), ci_pts(&f)]
        })
        .collect();
    Some(format!(
        "paired differences, {} minus each row, points (same episodes):\n{}",
        first.method,
        table(&["method", "Success", "Fixed Strict"], &cells)
    ))
}
