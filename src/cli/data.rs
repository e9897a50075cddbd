//! The benchmark's data: `gen` (episodes of a split), `show` (a room from above, or one of its
//! frames) and `export-ply` (a stage's fused point cloud).

use super::{progress, CliResult, Replace};
use std::path::{Path, PathBuf};
use unshuffle::io::{DirKind, Output, Shard};
use unshuffle::scene::camera::Intrinsics;
use unshuffle::scene::frames::Stage;
use unshuffle::sim::episode::{Episode, Observation, PoseNoise, Split, EPISODES_PER_LAYOUT};
use unshuffle::sim::frames::{render_stage, stage_frames, MAX_FRAMES, VISIBLE_PIXELS};
use unshuffle::sim::render::{render, stage_scene};
use unshuffle::sim::stats::Stats;
use unshuffle::Error;

#[derive(clap::Args)]
pub struct GenArgs {
    #[arg(long, value_enum)]
    split: Split,
    /// The multi-room house set (2-4 rooms with doors) instead of single rooms.
    #[arg(long)]
    houses: bool,
    /// Scenes with several identical objects: the same layouts, each object after the first
    /// an exact copy (category, colour, size) of one already placed with chance 1/2.
    #[arg(long)]
    twins: bool,
    /// At most this many episodes (layouts in turn, then episodes within each layout).
    #[arg(long)]
    episodes: Option<usize>,
    /// Generate shard I of N (0-based): the I-th of N contiguous ranges of the episodes'
    /// indices, into its own --out (the same episodes as the whole run's).
    #[arg(long)]
    shard: Option<Shard>,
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
    #[arg(long, default_value_t = MAX_FRAMES)]
    frames_per_stage: usize,
    /// Camera pose noise given to perception (not to the renderer), recorded in
    /// episode.json: standard deviations POSITION_M,YAW_DEG,HORIZON_DEG.
    #[arg(long, value_name = "POS,YAW,HORIZON")]
    pose_noise: Option<PoseNoise>,
    #[arg(long)]
    json: bool,
    #[arg(long)]
    out: PathBuf,
    #[command(flatten)]
    replace: Replace,
}

pub fn gen(a: GenArgs) -> CliResult {
    if !(1..=MAX_FRAMES).contains(&a.frames_per_stage) {
        return Err(Error::InvalidConfig(format!(
            "--frames-per-stage {}: must be 1 to {MAX_FRAMES}",
            a.frames_per_stage
        ))
        .into());
    }
    if a.episodes == Some(0) {
        return Err(Error::InvalidConfig("--episodes 0: nothing to generate".into()).into());
    }
    // The set is written whole or not at all: into a sibling temporary directory that takes
    // the place of --out at the end (an earlier set there is replaced; other files refuse).
    let out = Output::dir(&a.out, DirKind::Episodes, &[], a.replace.force)?;
    let observation = Observation {
        frames_per_stage: a.frames_per_stage,
        pose_noise: a.pose_noise.unwrap_or_default(),
    };
    let split = a.split;
    let total = split.layouts() * EPISODES_PER_LAYOUT;
    let n = a.episodes.unwrap_or(total).min(total);
    let indices = a.shard.map_or(0..n, |s| s.range(n));
    if let Some(s) = a.shard.filter(|_| indices.is_empty()) {
        return Err(format!("--shard {s}: no episodes in this shard").into());
    }
    let bar = progress(indices.len() as u64, "episodes");
    let intrinsics = Intrinsics::with_fov(224, 224, 90.0);
    let t0 = std::time::Instant::now();
    let mut visible = Vec::new();
    let mut made = Vec::with_capacity(indices.len());
    out.write_dir(|out| {
        // Layouts in turn first, so a small --episodes still covers many rooms.
        for i in indices.clone() {
            let (layout, index) = (i % split.layouts(), i / split.layouts());
            let mut e = Episode::generate_with(split, layout, index, a.houses, a.twins, intrinsics);
            e.observation = observation;
            let dir = out.join(&e.id);
            e.write(&dir)?;
            let measure = a.stats && (a.frames || i < a.visibility_sample);
            if a.frames || measure {
                let order = [Stage::Walkthrough, Stage::Unshuffle];
                let stages = order.map(|stage| render_stage(&e, stage, 0.0));
                if measure {
                    let [w, u] = stages.each_ref().map(|f| f.pixel_counts(e.objects.len()));
                    let changed: Vec<usize> = e.changed().collect();
                    visible.push(e.seen_in_both(&changed, [&w, &u]));
                }
                if a.frames {
                    for (f, stage) in stages.iter().zip(order) {
                        f.write(&dir.join(stage.dir_name()))?;
                    }
                }
            }
            made.push(e);
            bar.inc(1);
        }
        Ok(())
    })?;
    bar.finish_and_clear();
    let secs = t0.elapsed().as_secs_f64();
    eprintln!(
        "{} episodes in {secs:.2} s ({:.0} episodes/s); wrote {}",
        made.len(),
        made.len() as f64 / secs,
        a.out.display()
    );
    if a.stats {
        print_stats(&Stats::of(&made, &visible), a.houses, a.json)?;
    }
    Ok(())
}

fn print_stats(s: &Stats, houses: bool, json: bool) -> CliResult {
    let rows = s.rows(houses);
    if json {
        let out = serde_json::json!({ "stats": s, "rows": rows });
        println!("{}", serde_json::to_string_pretty(&out)?);
        return Ok(());
    }
    println!(
        "{} episodes; changes per episode 1..5: {:?}; openables per room {:.1}; moves on the same receptacle {:.1}%; visibility measured on {} episodes (>= {VISIBLE_PIXELS} pixels in each stage)",
        s.episodes,
        s.changes_histogram,
        s.openables_mean,
        100.0 * s.same_receptacle_share,
        s.visibility_episodes,
    );
    println!(
        "{:<48} {:>8}  {:<20} {:<14}",
        "statistic", "ours", "RoomR val / test", "band"
    );
    for r in rows {
        let band = match (r.band, r.within) {
            (Some([lo, hi]), Some(ok)) => format!("{lo}-{hi} {}", if ok { "ok" } else { "OUT" }),
            _ => "-".into(),
        };
        println!(
            "{:<48} {:>8.3}  {:<20} {:<14}",
            r.statistic, r.ours, r.roomr, band
        );
    }
    Ok(())
}

#[derive(clap::Args)]
pub struct ShowArgs {
    /// An episode directory or its episode.json.
    episode: PathBuf,
    /// Instead of the view from above, frame N of the exploration trajectory (rgb).
    #[arg(long)]
    frame: Option<usize>,
    #[arg(long, value_enum, default_value_t = Stage::Walkthrough)]
    stage: Stage,
    #[arg(long)]
    out: PathBuf,
}

/// The episode.json that `show` and `export-ply` read, given its directory or itself.
fn episode_file(path: &Path) -> PathBuf {
    if path.is_dir() {
        path.join("episode.json")
    } else {
        path.to_path_buf()
    }
}

pub fn show(a: ShowArgs) -> CliResult {
    let out = Output::file(&a.out, &[&episode_file(&a.episode)])?;
    let e = Episode::read(&a.episode)?;
    match a.frame {
        None => out.write_with(|p| unshuffle::sim::topdown::draw(&e, p))?,
        Some(i) => {
            let cams = unshuffle::sim::explore::trajectory(&e.goal_room(), MAX_FRAMES);
            let cam = cams.get(i).ok_or_else(|| {
                Error::InvalidConfig(format!(
                    "frame {i}: the trajectory has {} frames",
                    cams.len()
                ))
            })?;
            let f = render(&stage_scene(&e, a.stage), &e.intrinsics, cam);
            out.write_with(|p| f.save_rgb_png(e.intrinsics.width as usize, p))?;
        }
    }
    eprintln!("wrote {}", a.out.display());
    Ok(())
}

#[derive(clap::Args)]
pub struct ExportPlyArgs {
    episode: PathBuf,
    #[arg(long, value_enum, default_value_t = Stage::Walkthrough)]
    stage: Stage,
    #[arg(long)]
    out: PathBuf,
}

pub fn export_ply(a: ExportPlyArgs) -> CliResult {
    let json = episode_file(&a.episode);
    let dir = json.parent().map(PathBuf::from).unwrap_or_default();
    let stage_dir = dir.join(a.stage.dir_name());
    let out = Output::file(&a.out, &[&json, &stage_dir])?;
    let e = Episode::read(&a.episode)?;
    let frames = stage_frames(&dir, &e, a.stage, 0.0)?;
    unshuffle::perception::fuse::check_depth(&frames.depth)
        .map_err(|msg| format!("{}, {} stage: {msg}", json.display(), a.stage.dir_name()))?;
    let cloud = unshuffle::perception::fuse::fuse(&frames, &e.intrinsics);
    out.write_with(|p| cloud.write_ply(p))?;
    eprintln!(
        "{} points from {} frames ({} pixels without depth); wrote {}",
        cloud.xyz.len(),
        frames.frames,
        cloud.skipped,
        a.out.display()
    );
    Ok(())
}
