//! `unshuffle view`: one self-contained HTML page of an episode's perception and plans, from a
//! simulator episode, an `eval --dump` or a recording.

use super::plan::Recording;
use super::{CliResult, SamplerArgs};
use std::path::{Path, PathBuf};
use unshuffle::error::Error;
use unshuffle::io::Output;
use unshuffle::model::Weights;
use unshuffle::plan::recorded::PlanFile;
use unshuffle::plan::PlanParams;
use unshuffle::view::build::{self, record_of, RecordedPlan, ViewSettings};
use unshuffle::view::DEFAULT_POINTS;
use unshuffle::Device;

#[derive(clap::Args)]
pub struct ViewArgs {
    /// A simulator episode directory: perceived here and planned with every --weights (and
    /// --baseline), each plan executed and scored.
    episode: Option<PathBuf>,
    /// Weights to plan with, one plan layer each (repeatable); with a recording and no --plan,
    /// the plan's.
    #[arg(long)]
    weights: Vec<PathBuf>,
    /// Also plan with Kuhn-Munkres on the geometry + colour cost.
    #[arg(long)]
    baseline: bool,
    /// An `eval --dump` directory: draws one method's stored result (with --method, --episodes).
    #[arg(long)]
    dump: Option<PathBuf>,
    /// The dump's method: its directory name in the dump (rows.json's `dir`).
    #[arg(long)]
    method: Option<String>,
    /// The dumped episode to draw (needed when the dump holds several).
    #[arg(long)]
    episode_id: Option<String>,
    /// The directory holding the dump's episode directories (the clouds are rendered again).
    #[arg(long)]
    episodes: Option<PathBuf>,
    /// A recording: the goal stage's folder (depth.npy, rgb.npy, poses.npy), as `plan` reads it.
    #[arg(long)]
    walkthrough: Option<PathBuf>,
    #[arg(long)]
    unshuffle: Option<PathBuf>,
    #[arg(long)]
    intrinsics: Option<PathBuf>,
    #[arg(long)]
    openables: Option<PathBuf>,
    /// The recording's plan.json (from `unshuffle plan`); without it, --weights plans here.
    #[arg(long)]
    plan: Option<PathBuf>,
    /// Points drawn of both stages' clouds together.
    #[arg(long, default_value_t = DEFAULT_POINTS)]
    points: usize,
    #[command(flatten)]
    sampler: SamplerArgs,
    #[arg(long)]
    out: PathBuf,
}

fn invalid(msg: impl Into<String>) -> Box<dyn std::error::Error> {
    Box::new(Error::InvalidConfig(msg.into()))
}

/// The dumped episode file of `--method` (and `--episode-id`, or the only one there).
fn dump_file(
    dump: &Path,
    method: &str,
    id: Option<&str>,
) -> Result<PathBuf, Box<dyn std::error::Error>> {
    let dir = dump.join(method);
    if !dir.is_dir() {
        let mut methods: Vec<String> = std::fs::read_dir(dump)
            .map_err(Error::io(dump))?
            .filter_map(|e| e.ok())
            .filter(|e| e.path().is_dir())
            .map(|e| e.file_name().to_string_lossy().into_owned())
            .collect();
        methods.sort();
        return Err(invalid(format!(
            "{} has no method {method:?} (it has {})",
            dump.display(),
            methods.join(", ")
        )));
    }
    if let Some(id) = id {
        return Ok(dir.join(format!("{id}.json")));
    }
    let mut files: Vec<PathBuf> = std::fs::read_dir(&dir)
        .map_err(Error::io(&dir))?
        .filter_map(|e| e.ok().map(|e| e.path()))
        .filter(|p| p.extension().is_some_and(|x| x == "json"))
        .collect();
    match files.len() {
        1 => Ok(files.remove(0)),
        n => Err(invalid(format!(
            "{} holds {n} episodes: name one with --episode-id",
            dir.display()
        ))),
    }
}

pub fn view(dev: &Device, a: ViewArgs) -> CliResult {
    let s = ViewSettings {
        points: a.points,
        sampler: a.sampler.config(),
        plan: PlanParams::default(),
    };
    s.validate()?;
    let load = |paths: &[PathBuf]| -> unshuffle::Result<Vec<(String, Weights)>> {
        paths
            .iter()
            .map(|p| Ok((p.display().to_string(), Weights::load(p)?)))
            .collect()
    };
    let recorded = a.walkthrough.is_some() || a.unshuffle.is_some() || a.intrinsics.is_some();
    let sources = [a.episode.is_some(), a.dump.is_some(), recorded];
    if sources.iter().filter(|&&b| b).count() != 1 {
        return Err(invalid(
            "draw one of: an EPISODE directory, --dump with --method and --episodes, or a \
             recording (--walkthrough, --unshuffle, --intrinsics)",
        ));
    }
    let mut inputs: Vec<PathBuf> = a.weights.clone();
    let t0 = std::time::Instant::now();
    let (out, view) = if let Some(dir) = &a.episode {
        inputs.push(dir.clone());
        let out = claim(&a.out, &inputs)?;
        (
            out,
            build::episode(dev, dir, &load(&a.weights)?, a.baseline, &s)?,
        )
    } else if let Some(dump) = &a.dump {
        let (Some(method), Some(episodes)) = (&a.method, &a.episodes) else {
            return Err(invalid("--dump needs --method and --episodes"));
        };
        let file = dump_file(dump, method, a.episode_id.as_deref())?;
        inputs.extend([dump.clone(), episodes.clone()]);
        let out = claim(&a.out, &inputs)?;
        (out, build::dump(&file, episodes, &s)?)
    } else {
        let (Some(w), Some(u), Some(k)) = (&a.walkthrough, &a.unshuffle, &a.intrinsics) else {
            return Err(invalid(
                "a recording needs --walkthrough, --unshuffle and --intrinsics",
            ));
        };
        inputs.extend([w.clone(), u.clone(), k.clone()]);
        inputs.extend(a.openables.clone());
        inputs.extend(a.plan.clone());
        let out = claim(&a.out, &inputs)?;
        let rec = Recording::read(w, u, k, a.openables.as_deref())?;
        let models = load(&a.weights)?;
        let first = models.first().map(|(n, w)| (n.as_str(), w));
        let record = record_of(first)?;
        let plan_file;
        let planned = match (&a.plan, first) {
            (Some(path), _) => {
                plan_file = PlanFile::read(path)?;
                RecordedPlan::File(path, &plan_file)
            }
            (None, Some((name, w))) => RecordedPlan::Model(name, w),
            (None, None) => return Err(invalid("a recording needs --plan or --weights")),
        };
        let frames = [&rec.frames[0], &rec.frames[1]];
        (
            out,
            build::recording(dev, &rec.scene(), frames, &record, planned, &s)?,
        )
    };
    let page = view.page()?;
    out.write(page.as_bytes())?;
    let points: usize = view.clouds.iter().map(|c| c.points).sum();
    eprintln!(
        "wrote {} ({:.1} MB: {points} points, {} components, {} plans) in {:.1} s",
        a.out.display(),
        page.len() as f64 / 1e6,
        view.components.iter().map(Vec::len).sum::<usize>(),
        view.plans.len(),
        t0.elapsed().as_secs_f64()
    );
    Ok(())
}

fn claim(out: &Path, inputs: &[PathBuf]) -> unshuffle::Result<Output> {
    let inputs: Vec<&Path> = inputs.iter().map(PathBuf::as_path).collect();
    Output::file(out, &inputs)
}
