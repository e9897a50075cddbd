//! `unshuffle plan`: two recorded walkthroughs in, `plan.json` out (SPEC section 9).

use super::{CliResult, SamplerArgs};
use std::path::{Path, PathBuf};
use unshuffle::io::Output;
use unshuffle::model::Weights;
use unshuffle::perception::pipeline::Scene;
use unshuffle::plan::recorded::{
    check_frames, plan_recorded, read_intrinsics, read_openables, Additions, PlanFile,
};
use unshuffle::plan::{Confidence, PlanParams};
use unshuffle::scene::camera::Intrinsics;
use unshuffle::scene::frames::StageFrames;
use unshuffle::scene::openable::Openable;
use unshuffle::Device;

#[derive(clap::Args)]
pub struct PlanArgs {
    /// The goal stage's folder: depth.npy [F,H,W] (z-depth, metres), rgb.npy [F,H,W,3] u8,
    /// poses.npy [F,4,4] (camera to world, AI2-THOR's frame).
    #[arg(long)]
    walkthrough: PathBuf,
    /// The shuffled stage's folder, as --walkthrough.
    #[arg(long)]
    unshuffle: PathBuf,
    /// {"width", "height", "fx", "fy", "cx", "cy"} in pixels.
    #[arg(long)]
    intrinsics: PathBuf,
    #[arg(long)]
    weights: PathBuf,
    #[arg(long)]
    out: PathBuf,
    /// The scene's openable parts (a JSON list as episode.json's room.openables): openness
    /// changes near them become openness actions; without it they plan as moves.
    #[arg(long)]
    openables: Option<PathBuf>,
    /// Refine the camera poses of both stages against each other first (recorded poses that
    /// are not exact).
    #[arg(long)]
    register: bool,
    /// Correct the unshuffle stage's colours by the gain where both stages agree, and widen
    /// the colour threshold to their noise (a camera whose exposure or white balance changed
    /// between the walks).
    #[arg(long)]
    photometric: bool,
    #[command(flatten)]
    sampler: SamplerArgs,
    #[arg(long, default_value_t = PlanParams::default().move_threshold)]
    move_threshold: f64,
    #[arg(long, default_value_t = PlanParams::default().min_confidence)]
    min_confidence: f64,
    #[arg(long, value_enum, default_value_t = PlanParams::default().confidence)]
    confidence: Confidence,
    /// Print plan.json on stdout too.
    #[arg(long)]
    json: bool,
}

pub fn plan(dev: &Device, a: PlanArgs) -> CliResult {
    let mut inputs = vec![&a.walkthrough, &a.unshuffle, &a.intrinsics, &a.weights];
    inputs.extend(&a.openables);
    let inputs: Vec<&std::path::Path> = inputs.into_iter().map(PathBuf::as_path).collect();
    let out = Output::file(&a.out, &inputs)?;
    let rec = Recording::read(
        &a.walkthrough,
        &a.unshuffle,
        &a.intrinsics,
        a.openables.as_deref(),
    )?;
    let weights = Weights::load(&a.weights)?;
    let scene = rec.scene();
    let sampler = a.sampler.config();
    let params = PlanParams {
        move_threshold: a.move_threshold,
        min_confidence: a.min_confidence,
        confidence: a.confidence,
        ..PlanParams::default()
    };
    let t0 = std::time::Instant::now();
    let p = plan_recorded(
        dev,
        &weights,
        &scene,
        [&rec.frames[0], &rec.frames[1]],
        Additions {
            register: a.register,
            photometric: a.photometric,
        },
        sampler,
        &params,
    )?;
    let file = PlanFile::of(&p);
    let text = file.to_json();
    out.write(text.as_bytes())?;
    if a.json {
        println!("{text}");
    }
    eprintln!(
        "{} moves and {} openness actions on {} in {:.1} s; wrote {}",
        file.moves.len(),
        file.openness.len(),
        dev.describe(),
        t0.elapsed().as_secs_f64(),
        a.out.display()
    );
    Ok(())
}

/// Two recorded walkthroughs as `plan` and `view` read them: the stages' frames (checked
/// against the intrinsics), the intrinsics, the openables, and a name for the scene (the
/// folder holding the unshuffle walk).
pub struct Recording {
    pub frames: [StageFrames; 2],
    pub intrinsics: Intrinsics,
    pub openables: Vec<Openable>,
    pub id: String,
}

impl Recording {
    pub fn read(
        walkthrough: &Path,
        unshuffle: &Path,
        intrinsics: &Path,
        openables: Option<&Path>,
    ) -> unshuffle::Result<Self> {
        let intrinsics = read_intrinsics(intrinsics)?;
        let openables = openables
            .map(read_openables)
            .transpose()?
            .unwrap_or_else(|| {
                eprintln!(
                    "warning: no --openables: an opened or closed drawer or door plans as a move"
                );
                Vec::new()
            });
        let frames = [
            StageFrames::read_recorded(walkthrough)?,
            StageFrames::read_recorded(unshuffle)?,
        ];
        check_frames(
            [&frames[0], &frames[1]],
            &intrinsics,
            [&walkthrough.join("depth.npy"), &unshuffle.join("depth.npy")],
        )?;
        let id = unshuffle
            .parent()
            .and_then(|p| p.file_name())
            .map_or("recording".into(), |n| n.to_string_lossy().to_string());
        Ok(Self {
            frames,
            intrinsics,
            openables,
            id,
        })
    }

    pub fn scene(&self) -> Scene<'_> {
        Scene {
            id: &self.id,
            intrinsics: &self.intrinsics,
            openables: self.openables.as_slice().into(),
        }
    }
}
