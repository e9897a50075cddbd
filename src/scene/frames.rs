//! A stage's frames (SPEC section 9): what a recording of one stage is, whoever made it. The
//! simulator renders them (`sim::frames`), a user records them (`unshuffle plan`, AI2-THOR's
//! conversions in `camera`); both are read and written here.

use crate::error::{Error, Result};
use crate::io::npy;
use serde::{Deserialize, Serialize};
use std::path::Path;

/// The two stages of a rearrangement: the goal state (walkthrough) and the shuffled one.
#[derive(Clone, Copy, Debug, PartialEq, Eq, Serialize, Deserialize, clap::ValueEnum)]
#[serde(rename_all = "lowercase")]
pub enum Stage {
    Walkthrough,
    Unshuffle,
}

impl Stage {
    pub fn dir_name(self) -> &'static str {
        match self {
            Stage::Walkthrough => "walkthrough",
            Stage::Unshuffle => "unshuffle",
        }
    }
}

/// One stage's frames: `depth [F,H,W]` z-depth in metres (0 = no return), `rgb [F,H,W,3]`,
/// `ids [F,H,W]` (0 = background or unknown, k = object k - 1 where the producer knows its
/// objects: the simulator's `objects[k-1]`; recorded frames carry none), `poses [F,4,4]`
/// camera to world.
#[derive(Clone, Debug, PartialEq)]
pub struct StageFrames {
    pub frames: usize,
    pub height: usize,
    pub width: usize,
    pub depth: Vec<f32>,
    pub rgb: Vec<u8>,
    pub ids: Vec<u32>,
    pub poses: Vec<[[f32; 4]; 4]>,
}

impl StageFrames {
    /// Pixels of each of `objects` objects over all frames (index k for id k + 1).
    pub fn pixel_counts(&self, objects: usize) -> Vec<usize> {
        let mut counts = vec![0usize; objects];
        for &id in &self.ids {
            if let Some(c) = (id as usize).checked_sub(1).and_then(|k| counts.get_mut(k)) {
                *c += 1;
            }
        }
        counts
    }

    pub fn write(&self, dir: &Path) -> Result<()> {
        let (f, h, w) = (self.frames, self.height, self.width);
        npy::write(&dir.join("depth.npy"), &[f, h, w], &self.depth)?;
        npy::write(&dir.join("rgb.npy"), &[f, h, w, 3], &self.rgb)?;
        npy::write(&dir.join("ids.npy"), &[f, h, w], &self.ids)?;
        let poses: Vec<f32> = self
            .poses
            .iter()
            .flat_map(|m| m.iter().flatten().copied())
            .collect();
        npy::write(&dir.join("poses.npy"), &[f, 4, 4], &poses)
    }

    /// Reads a stage folder. `ids.npy` may be absent (recorded frames know no object ids):
    /// every pixel is then id 0.
    pub fn read(dir: &Path) -> Result<Self> {
        Self::read_stage(dir, true)
    }

    /// Reads a recorded stage folder: `depth.npy`, `rgb.npy` and `poses.npy`; an `ids.npy`
    /// beside them is not read (every pixel is id 0).
    pub fn read_recorded(dir: &Path) -> Result<Self> {
        Self::read_stage(dir, false)
    }

    fn read_stage(dir: &Path, with_ids: bool) -> Result<Self> {
        let name = |file: &str| dir.join(file);
        let ids_file = dir.join("ids.npy");
        let with_ids = with_ids && ids_file.exists();
        // The headers first: their shapes agree, and how many frames the budget takes.
        let ids_shape = with_ids
            .then(|| npy::shape::<u32>(&ids_file, 3))
            .transpose()?;
        let [f, h, w] = agreed_shape(
            &name,
            &npy::shape::<f32>(&name("depth.npy"), 3)?,
            &npy::shape::<u8>(&name("rgb.npy"), 4)?,
            ids_shape.as_deref(),
            &npy::shape::<f32>(&name("poses.npy"), 3)?,
        )?;
        let stride = thinning(&dir.display().to_string(), f, h * w)?;
        let depth = npy::read_every::<f32>(&name("depth.npy"), 3, stride)?;
        let rgb = npy::read_every::<u8>(&name("rgb.npy"), 4, stride)?;
        let ids = with_ids
            .then(|| npy::read_every::<u32>(&ids_file, 3, stride))
            .transpose()?;
        let mut poses = npy::read_f32(&name("poses.npy"), 3)?;
        poses.data = every(poses.data, 16, stride);
        poses.shape[0] = poses.shape[0].div_ceil(stride);
        Self::from_arrays(&name, depth, rgb, ids, poses)
    }

    /// A stage from its arrays (as the files hold them), checked: ranks, the frame count and
    /// resolution they agree on (the one that differs is named), rigid camera poses. A stage
    /// over `MAX_STAGE_PIXELS` keeps every n-th frame, with a warning. `name("depth.npy")`
    /// names an array in errors.
    pub fn from_arrays(
        name: &dyn Fn(&str) -> std::path::PathBuf,
        depth: npy::Array<f32>,
        rgb: npy::Array<u8>,
        ids: Option<npy::Array<u32>>,
        poses: npy::Array<f32>,
    ) -> Result<Self> {
        let [f, h, w] = agreed_shape(
            name,
            &depth.shape,
            &rgb.shape,
            ids.as_ref().map(|i| &i.shape[..]),
            &poses.shape,
        )?;
        for (i, m) in poses.data.chunks(16).enumerate() {
            if let Err(why) = rigid(m) {
                return Err(Error::Format {
                    path: name("poses.npy"),
                    msg: format!("frame {i}: {why}"),
                });
            }
        }
        let stride = thinning(&name("depth.npy").display().to_string(), f, h * w)?;
        let poses = every(poses.data, 16, stride);
        Ok(Self {
            frames: f.div_ceil(stride),
            height: h,
            width: w,
            depth: every(depth.data, h * w, stride),
            rgb: every(rgb.data, h * w * 3, stride),
            ids: ids.map_or_else(
                || vec![0; f.div_ceil(stride) * h * w],
                |ids| every(ids.data, h * w, stride),
            ),
            poses: poses
                .chunks(16)
                .map(|m| std::array::from_fn(|r| std::array::from_fn(|c| m[r * 4 + c])))
                .collect(),
        })
    }
}

/// The most pixels of one stage perception takes: 256 frames of 224 x 224, four times a
/// RoomR stage. Perception's time and memory follow a stage's pixels (and registration's
/// the square of its frames); a longer recording keeps every n-th frame.
pub const MAX_STAGE_PIXELS: usize = 256 * 224 * 224;

/// The stride that thins `frames` frames of `pixels` pixels each to `MAX_STAGE_PIXELS` (1:
/// all of them), with a warning naming `what` when it is over 1; an error when one frame is
/// over the budget.
fn thinning(what: &str, frames: usize, pixels: usize) -> Result<usize> {
    if pixels > MAX_STAGE_PIXELS {
        return Err(Error::Format {
            path: what.into(),
            msg: format!(
                "frames of {pixels} pixels, more than the {MAX_STAGE_PIXELS} a stage may \
                 have in all: record at a lower resolution"
            ),
        });
    }
    let fit = MAX_STAGE_PIXELS / pixels.max(1);
    let stride = frames.div_ceil(fit).max(1);
    if stride > 1 {
        eprintln!(
            "warning: {what}: {frames} frames of {pixels} pixels, more than the \
             {MAX_STAGE_PIXELS} pixels a stage may have: perception keeps every \
             {stride}th frame ({} of them)",
            frames.div_ceil(stride)
        );
    }
    Ok(stride)
}

/// Rows 0, `stride`, 2 `stride`, ... of `data` in rows of `row` elements.
fn every<T: Copy>(data: Vec<T>, row: usize, stride: usize) -> Vec<T> {
    if stride == 1 {
        return data;
    }
    data.chunks(row.max(1))
        .step_by(stride)
        .flatten()
        .copied()
        .collect()
}

/// The frame count and resolution `[F, H, W]` of a stage's arrays, from their shapes (as the
/// files hold them): ranks checked, and the count and resolution most of them agree on (the
/// array that differs is named).
fn agreed_shape(
    name: &dyn Fn(&str) -> std::path::PathBuf,
    depth: &[usize],
    rgb: &[usize],
    ids: Option<&[usize]>,
    poses: &[usize],
) -> Result<[usize; 3]> {
    let ranks = [
        ("depth.npy", depth, 3, "[F, H, W]"),
        ("rgb.npy", rgb, 4, "[F, H, W, 3]"),
        ("poses.npy", poses, 3, "[F, 4, 4]"),
    ];
    let id_rank = ids.map(|i| ("ids.npy", i, 3, "[F, H, W]"));
    for (file, shape, rank, want) in ranks.into_iter().chain(id_rank) {
        if shape.len() != rank {
            return Err(Error::Format {
                path: name(file),
                msg: format!("shape {shape:?}, expected {want}"),
            });
        }
    }
    let mut counts = vec![depth[0], rgb[0], poses[0]];
    let mut sizes = vec![[depth[1], depth[2]], [rgb[1], rgb[2]]];
    if let Some(ids) = ids {
        counts.push(ids[0]);
        sizes.push([ids[1], ids[2]]);
    }
    let f = majority(&counts);
    let [h, w] = majority(&sizes);
    if h.checked_mul(w).and_then(|p| p.checked_mul(3)).is_none() {
        return Err(Error::Format {
            path: name("depth.npy"),
            msg: format!("frames of {h} x {w} pixels do not fit memory"),
        });
    }
    let mut checks = vec![
        ("depth.npy", depth, vec![f, h, w]),
        ("rgb.npy", rgb, vec![f, h, w, 3]),
        ("poses.npy", poses, vec![f, 4, 4]),
    ];
    if let Some(ids) = ids {
        checks.push(("ids.npy", ids, vec![f, h, w]));
    }
    for (file, got, want) in checks {
        if *got != want[..] {
            return Err(Error::Format {
                path: name(file),
                msg: format!(
                    "shape {got:?}, expected {want:?} (the frames and resolution of the \
                     stage's other files)"
                ),
            });
        }
    }
    Ok([f, h, w])
}

/// The most common of `values` (the first of those tied).
fn majority<T: PartialEq + Copy>(values: &[T]) -> T {
    let count = |v: &T| values.iter().filter(|x| *x == v).count();
    let mut best = values[0];
    for v in values {
        if count(v) > count(&best) {
            best = *v;
        }
    }
    best
}

/// The farthest a camera may stand from the world origin, metres (houses are under 50 m).
const MAX_POSITION: f32 = 1e4;

/// How far R^T R of a camera pose may be from the identity.
const RIGID_TOLERANCE: f32 = 1e-4;

/// Whether a row-major 4x4 camera-to-world matrix is a rigid motion: R^T R = I within
/// `RIGID_TOLERANCE`, det R = +1, last row (0, 0, 0, 1), finite translation.
fn rigid(m: &[f32]) -> std::result::Result<(), String> {
    if let Some(v) = m.iter().find(|v| !v.is_finite()) {
        return Err(format!("element {v} is not finite"));
    }
    if let Some(t) = [m[3], m[7], m[11]].iter().find(|t| t.abs() > MAX_POSITION) {
        return Err(format!("translation {t} m: beyond {MAX_POSITION} m"));
    }
    let r = |i: usize, j: usize| m[i * 4 + j];
    for i in 0..3 {
        for j in 0..3 {
            let dot: f32 = (0..3).map(|k| r(k, i) * r(k, j)).sum();
            let want = if i == j { 1.0 } else { 0.0 };
            if (dot - want).abs() > RIGID_TOLERANCE {
                return Err(format!("not a rotation (R^T R [{i}][{j}] = {dot})"));
            }
        }
    }
    let det = r(0, 0) * (r(1, 1) * r(2, 2) - r(1, 2) * r(2, 1))
        - r(0, 1) * (r(1, 0) * r(2, 2) - r(1, 2) * r(2, 0))
        + r(0, 2) * (r(1, 0) * r(2, 1) - r(1, 1) * r(2, 0));
    if det < 0.0 {
        return Err("a reflection (det R = -1)".into());
    }
    if m[12..16] != [0.0, 0.0, 0.0, 1.0] {
        return Err(format!("last row {:?}, expected [0, 0, 0, 1]", &m[12..16]));
    }
    Ok(())
}
