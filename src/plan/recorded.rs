//! Plans from recorded observations (SPEC section 9, `unshuffle plan`): two stages' depth,
//! colour and camera poses and the camera's intrinsics in, one plan out, with nothing of the
//! simulator (no episode.json, no object ids).

use super::{infer, Plan, PlanParams};
use crate::backend::Device;
use crate::bridge::SamplerConfig;
use crate::error::{Error, Result};
use crate::model::{Transformer, Weights};
use crate::perception::pipeline::token_set;
use crate::perception::pipeline::{fit_mixtures, observe, Record, Scene};
use crate::scene::camera::Intrinsics;
use crate::scene::frames::StageFrames;
use crate::scene::openable::Openable;
use serde::{Deserialize, Serialize};
use std::path::Path;

/// The deepest a recorded depth pixel may be, metres (rooms and houses are under 50 m; 0, NaN
/// and inf are no return).
pub const MAX_DEPTH: f32 = 100.0;

/// The version of `plan.json` this build writes.
pub const PLAN_VERSION: u32 = 1;

/// One move of `plan.json`: pick what is at `from`, put it at `to`.
#[derive(Clone, Debug, PartialEq, Serialize, Deserialize)]
pub struct PlannedMove {
    /// Where the component is now (its mean), world metres.
    pub from: [f64; 3],
    /// Where it belongs: its goal-side partner's mean.
    pub to: [f64; 3],
    /// How far to turn the object about +y, degrees clockwise seen from above, as the
    /// alignment of its two sides' points found it; `null` when they did not align (then
    /// SPEC's rule: the longer floor-plane side along `to_covariance`'s major axis).
    pub yaw: Option<f64>,
    /// The chain-averaged probability of the chosen partner (SPEC section 7).
    pub confidence: f64,
    /// The share of chains that chose that partner themselves.
    pub agreement: f64,
    /// The partner's covariance, square metres.
    pub to_covariance: [[f64; 3]; 3],
}

/// `plan.json`: the moves in the order to make them, after the openness actions.
#[derive(Clone, Debug, PartialEq, Serialize, Deserialize)]
pub struct PlanFile {
    pub version: u32,
    pub moves: Vec<PlannedMove>,
    pub openness: Vec<super::OpennessAction>,
}

impl PlanFile {
    pub fn of(plan: &Plan) -> Self {
        Self {
            version: PLAN_VERSION,
            moves: plan
                .moves
                .iter()
                .map(|m| PlannedMove {
                    from: m.from,
                    to: m.to,
                    yaw: m.align.map(|a| a.yaw),
                    confidence: m.confidence,
                    agreement: m.agreement,
                    to_covariance: m.to_covariance,
                })
                .collect(),
            openness: plan.openness.clone(),
        }
    }

    pub fn to_json(&self) -> String {
        serde_json::to_string_pretty(self).expect("plans serialise")
    }

    /// A `plan.json` of this build's version (its numbers are checked by whoever draws or
    /// executes it).
    pub fn read(path: &Path) -> Result<Self> {
        let text = std::fs::read_to_string(path).map_err(Error::io(path))?;
        let file: PlanFile = serde_json::from_str(&text).map_err(|e| Error::Format {
            path: path.to_path_buf(),
            msg: format!("invalid plan: {e}"),
        })?;
        if file.version != PLAN_VERSION {
            return Err(Error::Format {
                path: path.to_path_buf(),
                msg: format!(
                    "plan version {}; this build reads version {PLAN_VERSION}",
                    file.version
                ),
            });
        }
        Ok(file)
    }
}

/// Reads an intrinsics file `{"width", "height", "fx", "fy", "cx", "cy"}` and checks it.
pub fn read_intrinsics(path: &Path) -> Result<Intrinsics> {
    let text = std::fs::read_to_string(path).map_err(Error::io(path))?;
    let bad = |msg: String| Error::Format {
        path: path.to_path_buf(),
        msg,
    };
    let k: Intrinsics = serde_json::from_str(&text).map_err(|e| bad(format!("invalid: {e}")))?;
    k.validate().map_err(bad)?;
    Ok(k)
}

/// Reads an openables file: a JSON list of openable parts as `episode.json`'s
/// `room.openables` holds them.
pub fn read_openables(path: &Path) -> Result<Vec<Openable>> {
    let text = std::fs::read_to_string(path).map_err(Error::io(path))?;
    let bad = |msg: String| Error::Format {
        path: path.to_path_buf(),
        msg,
    };
    let ops: Vec<Openable> = serde_json::from_str(&text).map_err(|e| {
        bad(format!(
            "invalid: {e} (expected a list of openables as episode.json's room.openables)"
        ))
    })?;
    check_openables(&ops).map_err(bad)?;
    Ok(ops)
}

/// Every openable's geometry in its domain (`Openable::validate`), the first bad one named.
pub fn check_openables(ops: &[Openable]) -> std::result::Result<(), String> {
    for (i, op) in ops.iter().enumerate() {
        op.validate().map_err(|e| format!("openables[{i}]: {e}"))?;
    }
    Ok(())
}

/// Checks two recorded stages against the intrinsics: at least one frame each, every frame
/// of the intrinsics' size. `names` name the stages' depth arrays in errors.
pub fn check_frames(frames: [&StageFrames; 2], k: &Intrinsics, names: [&Path; 2]) -> Result<()> {
    k.validate().map_err(Error::InvalidConfig)?;
    for (f, name) in frames.iter().zip(names) {
        let bad = |msg: String| Error::Format {
            path: name.to_path_buf(),
            msg,
        };
        if f.frames == 0 {
            return Err(bad("no frames".into()));
        }
        if (f.width, f.height) != (k.width as usize, k.height as usize) {
            return Err(bad(format!(
                "frames of {} x {} pixels; the intrinsics are {} x {}",
                f.width, f.height, k.width, k.height
            )));
        }
        crate::perception::fuse::check_depth(&f.depth).map_err(bad)?;
        if let Some(i) = f.depth.iter().position(|d| d.is_finite() && *d > MAX_DEPTH) {
            let (hw, w) = (f.height * f.width, f.width);
            return Err(bad(format!(
                "frame {}, pixel ({}, {}): depth {} beyond {MAX_DEPTH} m (depth is z in metres; \
                 a millimetre image wants dividing by 1000)",
                i / hw,
                i % w,
                i % hw / w,
                f.depth[i]
            )));
        }
    }
    Ok(())
}

/// What a recording's perception adds to the settings its weights were trained on.
#[derive(Clone, Copy, Debug, Default, PartialEq)]
pub struct Additions {
    /// Pose registration (`perception::register`).
    pub register: bool,
    /// The photometric correction (`perception::photometric`).
    pub photometric: bool,
}

/// Plans one recorded scene: perception with the settings `weights` were trained on (with
/// `add`'s registration and photometric correction), the bridge sampler with `sampler` (the scene is
/// episode 0 of its set: its noise is that of the first episode of an `eval`), and the plan
/// rule of `params`. The frames are the caller's to check first ([`check_frames`], which
/// names their files).
pub fn plan_recorded(
    dev: &Device,
    weights: &Weights,
    scene: &Scene,
    frames: [&StageFrames; 2],
    add: Additions,
    sampler: SamplerConfig,
    params: &PlanParams,
) -> Result<Plan> {
    let what = Path::new("the weights");
    let mut record = Record::from_json(weights.config.perception.as_ref(), what)?;
    record.settings.register |= add.register;
    record.settings.photometric |= add.photometric;
    record.settings.validate()?;
    params.validate()?;
    sampler.validate()?;
    let observed = observe(dev, scene, frames, &record.settings)?;
    let perceived = fit_mixtures(dev, &[observed], &record.settings.em)?;
    let tokens = token_set(&perceived, &record);
    let model = Transformer::new(dev, weights)?;
    let mut plans = infer(dev, &model, &tokens, sampler, params)?;
    Ok(plans.remove(0))
}
