//! An episode's frames (SPEC sections 3 and 9): rendered on demand from `episode.json` (the
//! simulator is deterministic, so frames are a cache), or read from `walkthrough/` and
//! `unshuffle/` when present (`gen --frames`, imported recordings).

use super::episode::{Episode, Stage};
use super::explore::trajectory;
use super::render::{render, stage_scene, CameraPose};
use crate::error::{Error, Result};
use crate::io::fingerprint::Fingerprint;
use crate::io::npy;
use crate::rng::{key_of, normal, normal_f64};
use rayon::prelude::*;
use std::path::Path;

pub use super::episode::{MAX_FRAMES, VISIBLE_PIXELS};

/// One stage's frames: `depth [F,H,W]` z-depth in metres (0 = no return), `rgb [F,H,W,3]`,
/// `ids [F,H,W]` (0 = background, k = objects[k-1]), `poses [F,4,4]` camera to world.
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

impl Stage {
    pub fn dir_name(self) -> &'static str {
        match self {
            Stage::Walkthrough => "walkthrough",
            Stage::Unshuffle => "unshuffle",
        }
    }
}

/// Renders a stage: the first `observation.frames_per_stage` frames of the trajectory, with
/// the observation's pose noise on the poses given out (not on the rendering); `depth_noise`
/// adds N(0, sigma^2) metres to every returned depth (the paper's robustness test uses 0.01).
/// Both noises are drawn from Philox keyed by the episode's seed.
pub fn render_stage(e: &Episode, stage: Stage, depth_noise: f64) -> StageFrames {
    let mut cams = trajectory(&e.goal_room(), MAX_FRAMES);
    cams.truncate(e.observation.frames_per_stage);
    let scene = stage_scene(e, stage);
    let (w, h) = (e.intrinsics.width as usize, e.intrinsics.height as usize);
    let mut out = StageFrames {
        frames: cams.len(),
        height: h,
        width: w,
        depth: Vec::with_capacity(cams.len() * w * h),
        rgb: Vec::with_capacity(cams.len() * w * h * 3),
        ids: Vec::with_capacity(cams.len() * w * h),
        poses: cams
            .iter()
            .enumerate()
            .map(|(f, c)| noisy_pose(e, stage, f, c).matrix())
            .collect(),
    };
    for cam in &cams {
        let frame = render(&scene, &e.intrinsics, cam);
        out.depth.extend(frame.depth);
        out.rgb.extend(frame.rgb);
        out.ids.extend(frame.ids);
    }
    add_depth_noise(&mut out, e, stage, depth_noise);
    out
}

/// Camera pose `cam` (frame `f` of `stage`) as perception is told it: with the episode's pose
/// noise, Gaussian on position (metres), yaw and horizon (degrees).
pub fn noisy_pose(e: &Episode, stage: Stage, f: usize, cam: &CameraPose) -> CameraPose {
    let n = e.observation.pose_noise;
    if n.is_zero() {
        return *cam;
    }
    let key = key_of(e.seed);
    let z = |c: u32| normal_f64([f as u32, stage as u32, c, 13], key);
    CameraPose {
        position: std::array::from_fn(|a| cam.position[a] + n.position * z(a as u32)),
        yaw: cam.yaw + n.yaw * z(3),
        horizon: cam.horizon + n.horizon * z(4),
    }
}

/// Adds N(0, sigma^2) metres to every returned depth (kept above 1 mm), drawn from Philox
/// keyed by the episode's seed: the same noise for rendered and for stored frames.
pub fn add_depth_noise(frames: &mut StageFrames, e: &Episode, stage: Stage, sigma: f64) {
    if sigma <= 0.0 {
        return;
    }
    let key = key_of(e.seed);
    let hw = frames.height * frames.width;
    frames.depth.par_iter_mut().enumerate().for_each(|(i, d)| {
        if *d > 0.0 {
            let (f, px) = ((i / hw.max(1)) as u32, (i % hw.max(1)) as u32);
            let z = normal([px, f, stage as u32, 11], key);
            *d = (*d + sigma as f32 * z).max(1e-3);
        }
    });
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
        let depth = npy::read::<f32>(&dir.join("depth.npy"), 3)?;
        let rgb = npy::read::<u8>(&dir.join("rgb.npy"), 4)?;
        let ids_file = dir.join("ids.npy");
        let ids = (with_ids && ids_file.exists())
            .then(|| npy::read::<u32>(&ids_file, 3))
            .transpose()?;
        let poses = npy::read_f32(&dir.join("poses.npy"), 3)?;
        Self::from_arrays(&|name| dir.join(name), depth, rgb, ids, poses)
    }

    /// A stage from its arrays (as the files hold them), checked: ranks, the frame count and
    /// resolution they agree on (the one that differs is named), rigid camera poses.
    /// `name("depth.npy")` names an array in errors.
    pub fn from_arrays(
        name: &dyn Fn(&str) -> std::path::PathBuf,
        depth: npy::Array<f32>,
        rgb: npy::Array<u8>,
        ids: Option<npy::Array<u32>>,
        poses: npy::Array<f32>,
    ) -> Result<Self> {
        let ranks = [
            ("depth.npy", &depth.shape, 3, "[F, H, W]"),
            ("rgb.npy", &rgb.shape, 4, "[F, H, W, 3]"),
            ("poses.npy", &poses.shape, 3, "[F, 4, 4]"),
        ];
        let id_rank = ids.as_ref().map(|i| ("ids.npy", &i.shape, 3, "[F, H, W]"));
        for (file, shape, rank, want) in ranks.into_iter().chain(id_rank) {
            if shape.len() != rank {
                return Err(Error::Format {
                    path: name(file),
                    msg: format!("shape {shape:?}, expected {want}"),
                });
            }
        }
        // The frame count and resolution most of the arrays agree on; the one that differs
        // is named.
        let mut counts = vec![depth.shape[0], rgb.shape[0], poses.shape[0]];
        let mut sizes = vec![
            [depth.shape[1], depth.shape[2]],
            [rgb.shape[1], rgb.shape[2]],
        ];
        if let Some(ids) = &ids {
            counts.push(ids.shape[0]);
            sizes.push([ids.shape[1], ids.shape[2]]);
        }
        let f = majority(&counts);
        let [h, w] = majority(&sizes);
        let mut checks = vec![
            ("depth.npy", &depth.shape, vec![f, h, w]),
            ("rgb.npy", &rgb.shape, vec![f, h, w, 3]),
            ("poses.npy", &poses.shape, vec![f, 4, 4]),
        ];
        if let Some(ids) = &ids {
            checks.push(("ids.npy", &ids.shape, vec![f, h, w]));
        }
        for (file, got, want) in checks {
            if *got != want {
                return Err(Error::Format {
                    path: name(file),
                    msg: format!(
                        "shape {got:?}, expected {want:?} (the frames and resolution of the \
                         stage's other files)"
                    ),
                });
            }
        }
        for (i, m) in poses.data.chunks(16).enumerate() {
            if let Err(why) = rigid(m) {
                return Err(Error::Format {
                    path: name("poses.npy"),
                    msg: format!("frame {i}: {why}"),
                });
            }
        }
        Ok(Self {
            frames: f,
            height: h,
            width: w,
            depth: depth.data,
            rgb: rgb.data,
            ids: ids.map_or_else(|| vec![0; f * h * w], |ids| ids.data),
            poses: poses
                .data
                .chunks(16)
                .map(|m| std::array::from_fn(|r| std::array::from_fn(|c| m[r * 4 + c])))
                .collect(),
        })
    }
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

/// The fingerprint of the episode directory `dir` (16 hex digits): its episode.json's
/// bytes, then the files of the stage folders beside it in name order (frames `gen
/// --frames` stored), so that a token set knows the episodes it was perceived from.
pub fn episode_fingerprint(dir: &Path) -> Result<String> {
    let mut h = Fingerprint::default().file(&dir.join("episode.json"))?;
    for stage in [Stage::Walkthrough, Stage::Unshuffle] {
        let sub = dir.join(stage.dir_name());
        let Ok(entries) = std::fs::read_dir(&sub) else {
            continue;
        };
        let mut files: Vec<std::path::PathBuf> = entries
            .flatten()
            .map(|e| e.path())
            .filter(|p| p.is_file())
            .collect();
        files.sort();
        for f in files {
            // The stage's name too: frames moved to the other stage are another episode.
            h = h.bytes(stage.dir_name().as_bytes()).file(&f)?;
        }
    }
    Ok(h.hex())
}

/// The stage's frames of the episode in `dir`: read from `dir/<stage>/` when present, else
/// rendered from its episode.json; `depth_noise` as [`render_stage`]'s, either way.
pub fn stage_frames(
    dir: &Path,
    e: &Episode,
    stage: Stage,
    depth_noise: f64,
) -> Result<StageFrames> {
    let sub = dir.join(stage.dir_name());
    if sub.join("depth.npy").exists() {
        let mut f = StageFrames::read(&sub)?;
        let k = &e.intrinsics;
        if (f.width, f.height) != (k.width as usize, k.height as usize) || f.frames == 0 {
            return Err(Error::Format {
                path: sub.join("depth.npy"),
                msg: format!(
                    "{} frames of {} x {} pixels; the episode's intrinsics are {} x {}",
                    f.frames, f.width, f.height, k.width, k.height
                ),
            });
        }
        if !depth_noise.is_finite() || depth_noise < 0.0 {
            return Err(Error::InvalidConfig(format!(
                "depth noise {depth_noise}: must be finite and not negative"
            )));
        }
        add_depth_noise(&mut f, e, stage, depth_noise);
        Ok(f)
    } else {
        Ok(render_stage(e, stage, depth_noise))
    }
}

#[cfg(test)]
mod tests {
    use super::*;
    use crate::sim::episode::{Intrinsics, Split};

    #[test]
    fn frames_round_trip_and_fuse_onto_their_objects() {
        let dir = std::env::temp_dir().join(format!("unshuffle-frames-{}", std::process::id()));
        let e = Episode::generate(Split::Test, 1, 3, false, Intrinsics::with_fov(48, 40, 90.0));
        let f = render_stage(&e, Stage::Unshuffle, 0.0);
        assert_eq!(f.frames, MAX_FRAMES);
        f.write(&dir.join("unshuffle")).unwrap();
        assert_eq!(stage_frames(&dir, &e, Stage::Unshuffle, 0.0).unwrap(), f);
        // Absent frames are rendered on demand, identically.
        assert_eq!(
            stage_frames(&dir, &e, Stage::Walkthrough, 0.0).unwrap(),
            render_stage(&e, Stage::Walkthrough, 0.0)
        );
        // Fused points of object k sit on that object's start box (within 2 mm of its bounds).
        let cloud = crate::perception::fuse::fuse(&f, &e.intrinsics);
        assert_eq!(cloud.xyz.len() + cloud.skipped, MAX_FRAMES * 48 * 40);
        for (p, &id) in cloud.xyz.iter().zip(&cloud.ids).filter(|(_, &id)| id > 0) {
            let b = e.objects[id as usize - 1].start.oriented_box();
            let (s, c) = b.yaw.to_radians().sin_cos();
            let r = [
                p[0] as f64 - b.center[0],
                p[1] as f64 - b.center[1],
                p[2] as f64 - b.center[2],
            ];
            let l = [r[0] * c - r[2] * s, r[1], r[0] * s + r[2] * c];
            assert!(
                (0..3).all(|a| l[a].abs() <= b.size[a] / 2.0 + 2e-3),
                "point {p:?} off object {id}"
            );
        }
        // Depth noise changes returned depths only, deterministically.
        let noisy = render_stage(&e, Stage::Unshuffle, 0.01);
        assert_eq!(noisy, render_stage(&e, Stage::Unshuffle, 0.01));
        assert!(noisy
            .depth
            .iter()
            .zip(&f.depth)
            .all(|(a, b)| (*b == 0.0) == (*a == 0.0)));
        cloud.write_ply(&dir.join("c.ply")).unwrap();
        let head = std::fs::read(dir.join("c.ply")).unwrap();
        assert!(head.starts_with(b"ply\nformat binary_little_endian 1.0\n"));
        std::fs::remove_dir_all(&dir).unwrap();
    }

    /// The exploration budget keeps the trajectory's first N frames; pose noise changes the
    /// poses given out (deterministically) and nothing that was rendered.
    #[test]
    fn observation_knobs_cut_frames_and_perturb_only_the_poses() {
        use crate::sim::episode::{Observation, PoseNoise};
        let mut e = Episode::generate(Split::Val, 2, 1, false, Intrinsics::with_fov(32, 24, 90.0));
        let full = render_stage(&e, Stage::Walkthrough, 0.0);
        e.observation = Observation {
            frames_per_stage: 16,
            pose_noise: PoseNoise::default(),
        };
        let cut = render_stage(&e, Stage::Walkthrough, 0.0);
        assert_eq!(cut.frames, 16);
        let px = 32 * 24;
        assert_eq!(cut.depth[..], full.depth[..16 * px]);
        assert_eq!(cut.poses[..], full.poses[..16]);
        e.observation.pose_noise = "0.05,2,1".parse().unwrap();
        let noisy = render_stage(&e, Stage::Walkthrough, 0.0);
        assert_eq!(noisy, render_stage(&e, Stage::Walkthrough, 0.0));
        assert_eq!(
            (noisy.depth.clone(), noisy.ids.clone()),
            (cut.depth.clone(), cut.ids.clone())
        );
        let moved: Vec<f32> = noisy
            .poses
            .iter()
            .zip(&cut.poses)
            .map(|(a, b)| ((a[0][3] - b[0][3]).powi(2) + (a[2][3] - b[2][3]).powi(2)).sqrt())
            .collect();
        let mean = moved.iter().sum::<f32>() / moved.len() as f32;
        // Two axes of sigma 5 cm: a mean offset of sigma sqrt(pi / 2) = 6.3 cm.
        assert!((0.03..0.1).contains(&mean), "mean offset {mean}");
        // The other stage's noise is its own.
        let other = render_stage(&e, Stage::Unshuffle, 0.0);
        assert_ne!(other.poses, noisy.poses);
    }
}
