//! `unshuffle eval` (every method on a directory of episodes: the RoomR metrics table of SPEC
//! section 8) and `unshuffle run` (the main job: eval on the shipped data).

use super::perceive::PerceptionArgs;
use super::results::{
    condition_table, failures_table, metrics_table, paired_table, write_dump, Row,
};
use super::{progress, CliResult, Replace};
use std::path::{Path, PathBuf};
use unshuffle::bridge::SamplerConfig;
use unshuffle::episodes::condition::Condition;
use unshuffle::eval::baselines::GeometryCost;
use unshuffle::eval::run::{evaluate, EvalConfig, Method};
use unshuffle::io::fingerprint::Fingerprint;
use unshuffle::io::shard::episode_set;
use unshuffle::io::{DirKind, Output, Shard, ShardOf};
use unshuffle::model::Weights;
use unshuffle::plan::{Confidence, Placement, PlanParams};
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
    /// Chains per episode (repeatable: a sweep, a diffusion row each; the oracle row uses the
    /// first).
    #[arg(long = "chains", default_values_t = [16])]
    chains: Vec<usize>,
    #[arg(long, default_value_t = 0)]
    seed: u64,
    /// At most this many episodes (in name order).
    #[arg(long)]
    limit: Option<usize>,
    /// Leave out the first N episodes (in name order) before --limit: one shard of a run too
    /// long for one go, each with its own --dump, made one table by `unshuffle merge`.
    #[arg(long, default_value_t = 0)]
    skip: usize,
    /// Evaluate shard I of N (0-based): the I-th of N contiguous ranges of the episodes, with
    /// its own --dump (instead of --skip and --limit); `unshuffle merge` makes one table.
    #[arg(long, conflicts_with_all = ["skip", "limit"])]
    shard: Option<Shard>,
    #[command(flatten)]
    perception: PerceptionArgs,
    /// Moves shorter than this are not made, metres (repeatable: a sweep, one row each).
    #[arg(long = "move-threshold", default_values_t = [PlanParams::default().move_threshold])]
    move_threshold: Vec<f64>,
    /// Predictions less confident than this are not acted on (repeatable: a sweep).
    #[arg(long = "min-confidence", default_values_t = [PlanParams::default().min_confidence])]
    min_confidence: Vec<f64>,
    /// How a moved object is placed (repeatable: a comparison, one row each): `aligned` moves
    /// its box by the motion that aligns its two components' points (SPEC's rule where they do
    /// not align), `mean` by SPEC's rule alone (box centre at the partner's mean).
    #[arg(long = "placement", value_enum, default_values_t = [PlanParams::default().placement])]
    placement: Vec<Placement>,
    /// The confidence that --min-confidence applies to (repeatable: a comparison, one row
    /// each): `probability`, the chain-averaged probability of the chosen partner (SPEC), or
    /// `agreement`, the share of chains that chose it.
    #[arg(long = "confidence", value_enum, default_values_t = [PlanParams::default().confidence])]
    confidence: Vec<Confidence>,
    #[arg(long, default_value_t = PlanParams::default().pick_radius)]
    pick_radius: f64,
    /// The geometry + colour baseline's cost weights RGB,SHAPE,COUNT,STAY, optionally with
    /// ,DISTANCE,HEIGHT,WEIGHT (metres, metres, ln pi; repeatable: a sweep).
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
    /// Write one JSON per episode and method here (METHOD/ID.json, with rows.json), whole.
    #[arg(long)]
    dump: Option<PathBuf>,
    #[command(flatten)]
    replace: Replace,
    /// Conditions of the observations (repeatable: each a pass over the same episodes, every
    /// row prefixed with its name): `clean`, or `+`-joined `frames=N` (the exploration
    /// budget), `depth=METRES` (depth noise), `pose=POSITION_M,YAW_DEG,HORIZON_DEG` (camera
    /// pose noise), `register` (pose registration before fusion); e.g. `pose=0.01,1,1+register`.
    #[arg(long = "condition")]
    conditions: Vec<Condition>,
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

/// The main job's sampling steps and chains.
const RUN_STEPS: usize = 20;
const RUN_CHAINS: usize = 8;

/// The main job: every method on the shipped episodes with the shipped models, perceived with
/// the defaults the models' training tokens were perceived with.
pub fn run(dev: &Device, a: RunArgs) -> CliResult {
    let plan = PlanParams::default();
    let args = EvalArgs {
        episodes: a.data.join("episodes"),
        weights: vec![
            a.data.join("pointer.safetensors"),
            a.data.join("regress.safetensors"),
            a.data.join("coordinates.safetensors"),
        ],
        methods: Vec::new(),
        // Chosen on 200 validation episodes (README, "Results v2"): 10 to 200 steps and 1 to
        // 64 chains give the same Success within half a point; 8 x 20 keeps `run` under 30 s.
        sample_steps: vec![RUN_STEPS],
        chains: vec![RUN_CHAINS],
        seed: 0,
        limit: None,
        skip: 0,
        shard: None,
        perception: PerceptionArgs::defaults(),
        move_threshold: vec![plan.move_threshold],
        min_confidence: vec![plan.min_confidence],
        placement: vec![plan.placement],
        confidence: vec![plan.confidence],
        pick_radius: plan.pick_radius,
        geometry_cost: vec![GeometryCost::default()],
        batch: 64,
        tokens: None,
        allow_settings_mismatch: false,
        dump: None,
        replace: Replace { force: false },
        conditions: Vec::new(),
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
                .flat_map(|&sample_steps| {
                    self.chains.iter().map(move |&chains| SamplerConfig {
                        sample_steps,
                        eta: 1.0,
                        chains,
                        seed: self.seed,
                    })
                })
                .collect(),
            plans: self
                .move_threshold
                .iter()
                .flat_map(|&move_threshold| {
                    self.min_confidence.iter().flat_map(move |&min_confidence| {
                        self.placement.iter().flat_map(move |&placement| {
                            self.confidence.iter().map(move |&confidence| PlanParams {
                                move_threshold,
                                min_confidence,
                                pick_radius: self.pick_radius,
                                placement,
                                confidence,
                            })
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
            first_episode: self.skip,
            condition: Condition::default(),
        }
    }
}

/// What a dump records of its run, which `merge` holds equal between shards: every setting
/// that changes a row, the models' and token set's fingerprints, and the whole episode set's
/// (the shards of one run differ only in their episode range).
fn run_record(
    a: &EvalArgs,
    all: &[PathBuf],
) -> unshuffle::Result<serde_json::Map<String, serde_json::Value>> {
    use serde_json::json;
    let file = |p: &Path| Ok::<_, unshuffle::Error>(Fingerprint::default().file(p)?.hex());
    let weights = a
        .weights
        .iter()
        .map(|w| file(w))
        .collect::<Result<Vec<_>, _>>()?;
    let tokens = a
        .tokens
        .as_ref()
        .map(|t| file(&t.join("meta.json")))
        .transpose()?;
    let strings = |v: &mut dyn Iterator<Item = String>| v.collect::<Vec<String>>();
    let record = json!({
        "episode_set": episode_set(all)?,
        "episodes_in_set": all.len(),
        "weights": weights,
        "tokens": tokens,
        "methods": a.methods,
        "sample_steps": a.sample_steps,
        "chains": a.chains,
        "seed": a.seed,
        "move_threshold": a.move_threshold,
        "min_confidence": a.min_confidence,
        "placement": a.placement,
        "confidence": a.confidence,
        "pick_radius": a.pick_radius,
        "geometry_cost": a.geometry_cost,
        "perception": a.perception.settings(),
        "depth_noise": a.perception.depth_noise,
        "conditions": strings(&mut a.conditions.iter().map(|c| c.to_string())),
        "allow_settings_mismatch": a.allow_settings_mismatch,
    });
    Ok(record.as_object().cloned().expect("json! of an object"))
}

/// `unshuffle eval`: the comparison table of SPEC section 8.
pub fn eval(dev: &Device, a: &EvalArgs) -> CliResult {
    if a.limit == Some(0) {
        return Err("--limit 0: nothing to evaluate".into());
    }
    // The dump is claimed before any work: refused at once where it would replace what
    // unshuffle did not write or one of the inputs.
    let dump = match &a.dump {
        Some(d) => {
            let mut inputs = vec![a.episodes.as_path()];
            inputs.extend(a.weights.iter().map(PathBuf::as_path));
            inputs.extend(a.tokens.as_deref());
            Some(Output::dir(d, DirKind::EvalDump, &inputs, a.replace.force)?)
        }
        None => None,
    };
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
    // Without --rule, the models' own (run: the shipped v2 models perceive as they were
    // trained; README, "Fused surfaces").
    let a = &EvalArgs {
        perception: a.perception.following(&models)?,
        ..a.clone()
    };
    let all = Episode::list(&a.episodes)?;
    let (record, shard) = match (&dump, a.shard) {
        (Some(_), s) => (
            run_record(a, &all)?,
            s.map(|s| ShardOf::new(s, &all)).transpose()?,
        ),
        (None, _) => (serde_json::Map::new(), None),
    };
    let (skip, limit) = match a.shard {
        Some(s) => {
            let r = s.range(all.len());
            if r.is_empty() {
                return Err(format!("--shard {s}: no episodes in this shard").into());
            }
            (r.start, Some(r.len()))
        }
        None => (a.skip, a.limit),
    };
    let a = &EvalArgs {
        skip,
        limit,
        shard: None,
        ..a.clone()
    };
    if a.skip >= all.len() {
        return Err(format!(
            "--skip {}: {} has {} episodes",
            a.skip,
            a.episodes.display(),
            all.len()
        )
        .into());
    }
    let dirs: Vec<PathBuf> = all
        .into_iter()
        .skip(a.skip)
        .take(a.limit.unwrap_or(usize::MAX))
        .collect();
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
    let conditions = if a.conditions.is_empty() {
        vec![None]
    } else {
        a.conditions.iter().map(Some).collect()
    };
    let base = a.config();
    // Every condition's configuration first: a bad one fails before minutes of perception.
    let configs = conditions
        .iter()
        .map(|c| c.map_or(Ok(base.clone()), |c| base.under(c)))
        .collect::<Result<Vec<_>, unshuffle::Error>>()?;
    let mut rows = Vec::new();
    for (condition, cfg) in conditions.iter().zip(&configs) {
        let what = condition.map_or("episodes perceived".into(), |c| format!("{c}: episodes"));
        let bar = progress(dirs.len() as u64, &what);
        let mut these = evaluate(dev, &dirs, &models, &methods, cfg, &mut || bar.inc(1))?;
        bar.finish_and_clear();
        if let Some(c) = condition {
            for r in &mut these {
                r.method = format!("{c}: {}", r.method);
            }
        }
        rows.push(these);
    }
    let all: Vec<_> = rows.iter().flatten().cloned().collect();
    if let Some(dump) = &dump {
        write_dump(dump, record, shard, &all)?;
    }
    if a.json {
        println!("{}", serde_json::to_string_pretty(&all)?);
        return Ok(());
    }
    let list = |v: &[usize]| {
        v.iter()
            .map(|s| s.to_string())
            .collect::<Vec<_>>()
            .join("/")
    };
    println!(
        "{} episodes on {}, {} chains x {} steps{}",
        dirs.len(),
        dev.describe(),
        list(&a.chains),
        list(&a.sample_steps),
        a.tokens
            .as_ref()
            .map_or(String::new(), |t| format!(", tokens from {}", t.display()))
    );
    for these in &rows {
        let these: Vec<Row> = these.iter().map(Row::from).collect();
        println!("{}", metrics_table(&these));
        if let Some(failures) = failures_table(&these) {
            println!("\n{failures}");
        }
        if let Some(diffs) = paired_table(&these) {
            println!("\n{diffs}");
        }
    }
    if rows.len() > 1 {
        println!("\n{}", condition_table(&a.conditions, &rows));
    }
    Ok(())
}
