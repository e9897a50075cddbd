//! Perception's commands: `perceive` (episodes to a token set, with its quality) and `fit-gmm`
//! (batched EM on arrays).

use super::{progress, CliResult, Replace};
use std::path::{Path, PathBuf};
use unshuffle::episodes::condition::Condition;
use unshuffle::episodes::perceive::{perceive_set, select_episodes};
use unshuffle::episodes::quality::Quality;
use unshuffle::io::{npy, DirKind, Output, Shard};
use unshuffle::model::Weights;
use unshuffle::perception::difference::{DiffParams, Rule};
use unshuffle::perception::gmm::{self, EmBatch, EmParams};
use unshuffle::perception::pipeline::{Record, Settings};
use unshuffle::perception::tsdf::FusionParams;
use unshuffle::{Device, Error};

/// Perception settings (SPEC section 4 defaults).
#[derive(clap::Args, Clone, Debug)]
pub struct PerceptionArgs {
    /// Voxel edge for differencing (v1) and clustering, metres.
    #[arg(long, default_value_t = DiffParams::default().voxel)]
    voxel: f32,
    /// How much farther the other stage must have seen through a point, metres (v2: at zero
    /// range, and the half-width of "the same place").
    #[arg(long, default_value_t = DiffParams::default().margin)]
    margin: f32,
    /// Differencing rule: v1 (voxel neighbourhood and free space), v2 (projection into the
    /// other stage's frames: free space, or the same place in another colour) or v3 (v2's
    /// changes, their points placed on each stage's fused surface; colour against the
    /// surroundings for revealed surfaces under noise, components seen in few frames dropped).
    /// Default v3; `eval` with `--weights` and without it perceives as the first model's
    /// training tokens were (the shipped models': v2).
    #[arg(long, value_enum)]
    rule: Option<Rule>,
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
    pub depth_noise: f64,
    /// Refine the camera poses of both stages against each other before fusion (for recorded
    /// poses that are not exact; README, "Hard conditions").
    #[arg(long)]
    pub register: bool,
    /// Correct the unshuffle stage's colours by the gain where both stages agree, and raise
    /// the colour threshold to the noise there (cameras whose exposure or white balance change
    /// between the walks; README, "Photometric changes").
    #[arg(long)]
    pub photometric: bool,
    /// v3: the voxel edge of each stage's fused volume, metres.
    #[arg(long, default_value_t = FusionParams::default().voxel)]
    fusion_voxel: f32,
    /// v3: the volume's truncation distance without depth noise, metres (three standard
    /// deviations of the stated noise join it).
    #[arg(long, default_value_t = FusionParams::default().truncation)]
    truncation: f32,
    /// v3: take every pixel's colour from the volume too (averaged over the frames).
    #[arg(long)]
    fused_colour: bool,
    /// v3: change components seen in fewer frames of their stage are noise (one frame posed
    /// wrongly makes such a component).
    #[arg(long, default_value_t = FusionParams::default().min_views)]
    min_views: usize,
    /// v3 under depth noise: each frame's depth first becomes the median of the window of this
    /// radius around it, pixels (0 to 3; 0: none).
    #[arg(long, default_value_t = FusionParams::default().median)]
    median: usize,
    /// v3: the median is taken from this depth noise up, metres.
    #[arg(long, default_value_t = FusionParams::default().median_from)]
    median_from: f32,
    /// v3 after the median: the change rule's margins take this share of the depth noise.
    #[arg(long, default_value_t = FusionParams::default().median_noise)]
    median_noise: f32,
}

impl PerceptionArgs {
    /// The defaults, noise-free, with the rule left to `following` (or v3).
    pub fn defaults() -> Self {
        let s = Settings::default();
        Self {
            voxel: s.diff.voxel,
            margin: s.diff.margin,
            rule: None,
            margin_per_metre: s.diff.margin_per_metre,
            colour: s.diff.colour,
            split_chroma: s.split_chroma,
            min_points: s.min_points,
            depth_noise: 0.0,
            register: s.register,
            photometric: s.photometric,
            fusion_voxel: s.fusion.voxel,
            truncation: s.fusion.truncation,
            fused_colour: s.fusion.colour,
            min_views: s.fusion.min_views,
            median: s.fusion.median,
            median_from: s.fusion.median_from,
            median_noise: s.fusion.median_noise,
        }
    }

    /// These arguments with the rule, where none was given, that `models[0]`'s training tokens
    /// were perceived with (a model without a record: version 1's, as `eval` warns).
    pub fn following(&self, models: &[(String, Weights)]) -> Result<Self, Error> {
        let mut out = self.clone();
        if let (None, Some((name, w))) = (self.rule, models.first()) {
            let record = Record::from_json(w.config.perception.as_ref(), Path::new(name))?;
            out.rule = Some(record.settings.diff.rule);
        }
        Ok(out)
    }

    pub fn settings(&self) -> Settings {
        Settings {
            diff: DiffParams {
                voxel: self.voxel,
                margin: self.margin,
                rule: self.rule.unwrap_or(DiffParams::default().rule),
                margin_per_metre: self.margin_per_metre,
                depth_noise: self.depth_noise as f32,
                colour: self.colour,
            },
            min_points: self.min_points,
            em: EmParams::default(),
            split_chroma: self.split_chroma,
            register: self.register,
            photometric: self.photometric,
            fusion: FusionParams {
                voxel: self.fusion_voxel,
                truncation: self.truncation,
                colour: self.fused_colour,
                min_views: self.min_views,
                median: self.median,
                median_from: self.median_from,
                median_noise: self.median_noise,
            },
        }
    }
}

#[derive(clap::Args)]
pub struct PerceiveArgs {
    /// A directory of episode directories (`unshuffle gen` output).
    #[arg(long)]
    episodes: PathBuf,
    /// At most this many episodes (in name order).
    #[arg(long)]
    limit: Option<usize>,
    /// Perceive shard I of N (0-based): the I-th of N contiguous ranges of the episodes
    /// (after --limit); `unshuffle merge` makes the shards' sets the whole run's.
    #[arg(long)]
    shard: Option<Shard>,
    #[arg(long)]
    out: PathBuf,
    #[command(flatten)]
    replace: Replace,
    #[command(flatten)]
    perception: PerceptionArgs,
    /// Observe the episodes under this condition, as `eval --condition` does (`frames=N`,
    /// `depth=METRES`, `pose=POSITION_M,YAW_DEG,HORIZON_DEG`, `register`, `exposure=G`,
    /// `colour-noise=N`, joined by `+`; its depth noise replaces --depth-noise), recorded in
    /// the token set: a training set for that condition.
    #[arg(long, default_value = "clean")]
    condition: Condition,
    /// Episodes per EM batch.
    #[arg(long, default_value_t = 64)]
    batch: usize,
    #[arg(long)]
    json: bool,
}

pub fn run_perceive(dev: &Device, a: PerceiveArgs) -> CliResult {
    if a.limit == Some(0) {
        return Err("--limit 0: nothing to perceive".into());
    }
    // Beside the directory, which is replaced whole at the end (refused now, not after the
    // work, when it holds other files).
    let out = Output::dir(&a.out, DirKind::Tokens, &[&a.episodes], a.replace.force)?;
    let selection = select_episodes(&a.episodes, a.limit, a.shard)?;
    let bar = progress(selection.dirs.len() as u64, "episodes");
    let t0 = std::time::Instant::now();
    let record = Record {
        settings: a.perception.settings(),
        depth_noise: a.perception.depth_noise,
    };
    let (set, q) = perceive_set(dev, &selection, &record, &a.condition, a.batch, &mut || {
        bar.inc(1)
    })?;
    bar.finish_and_clear();
    let secs = t0.elapsed().as_secs_f64();
    set.write_to(&out)?;
    if a.json {
        println!("{}", serde_json::to_string_pretty(&q)?);
    } else {
        println!(
            "{} episodes on {} in {secs:.1} s ({:.2} episodes/s); wrote {}",
            q.episodes,
            dev.describe(),
            q.episodes as f64 / secs,
            a.out.display()
        );
        print_quality(&q);
    }
    Ok(())
}

fn print_quality(q: &Quality) {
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

#[derive(clap::Args)]
pub struct FitGmmArgs {
    #[arg(long)]
    input: PathBuf,
    #[arg(long)]
    out: PathBuf,
    #[command(flatten)]
    replace: Replace,
    #[arg(long, default_value_t = EmParams::default().reg_covar)]
    reg_covar: f64,
    #[arg(long, default_value_t = EmParams::default().tol)]
    tol: f64,
    #[arg(long, default_value_t = EmParams::default().max_iter)]
    max_iter: usize,
}

/// `unshuffle fit-gmm`: the arrays of a batch in, the mixtures out (SPEC's file names).
pub fn fit_gmm(dev: &Device, a: FitGmmArgs) -> CliResult {
    let (input, out) = (a.input.as_path(), a.out.as_path());
    let p = EmParams {
        reg_covar: a.reg_covar,
        tol: a.tol,
        max_iter: a.max_iter,
    };
    p.validate()?;
    let output = Output::dir(out, DirKind::Mixtures, &[input], a.replace.force)?;
    let points = npy::read_f32(&input.join("points.npy"), 2)?;
    let scene = npy::read::<u32>(&input.join("scene.npy"), 1)?;
    let labels = npy::read::<u32>(&input.join("labels.npy"), 1)?;
    let bad = |name: &str, msg: String| Error::Format {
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
    let offsets = gmm::scene_offsets(&scene.data).map_err(|msg| bad("scene.npy", msg))?;
    let b = offsets.len() - 1;
    let k = labels.data.iter().max().map_or(1, |&l| l as usize + 1);
    if k > gmm::MAX_COMPONENTS {
        Err(bad(
            "labels.npy",
            format!(
                "label {}: at most {} components a scene",
                k - 1,
                gmm::MAX_COMPONENTS
            ),
        ))?;
    }

    let pts: Vec<[f32; 3]> = points.data.chunks(3).map(|c| [c[0], c[1], c[2]]).collect();
    let batch = EmBatch {
        points: &pts,
        offsets: &offsets,
        labels: &labels.data,
        k,
    };
    batch.check_points().map_err(|e| match e {
        Error::Shape { msg, .. } => bad("points.npy", msg),
        e => e,
    })?;
    let t0 = std::time::Instant::now();
    let m = gmm::fit(dev, &batch, &p)?;
    let secs = t0.elapsed().as_secs_f64();
    output.write_dir(|tmp| write_mixture_files(tmp, &m))?;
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

/// The mixtures' files, into fit-gmm's output directory (written whole).
fn write_mixture_files(out: &Path, m: &gmm::Mixtures) -> unshuffle::Result<()> {
    let (b, k) = (m.scenes, m.k);
    let f32s = |v: &mut dyn Iterator<Item = f64>| v.map(|x| x as f32).collect::<Vec<f32>>();
    let weights = f32s(&mut m.weights.iter().copied());
    npy::write(&out.join("weights.npy"), &[b, k], &weights)?;
    let means = f32s(&mut m.means.iter().flatten().copied());
    npy::write(&out.join("means.npy"), &[b, k, 3], &means)?;
    let covariances = f32s(&mut m.covariances.iter().flatten().flatten().copied());
    npy::write(&out.join("covariances.npy"), &[b, k, 3, 3], &covariances)?;
    let loglik = f32s(&mut m.loglik.iter().copied());
    npy::write(&out.join("loglik.npy"), &[b], &loglik)?;
    npy::write(&out.join("iterations.npy"), &[b], &m.iterations)?;
    let empty: Vec<u8> = m.empty.iter().map(|&e| e as u8).collect();
    npy::write(&out.join("empty.npy"), &[b, k], &empty)
}
