//! An episode's frames (SPEC sections 3 and 9): rendered on demand from `episode.json` (the
//! simulator is deterministic, so frames are a cache), or read from `walkthrough/` and
//! `unshuffle/` when present (`gen --frames`, imported recordings). The frames themselves are
//! `scene::frames::StageFrames`, the type recorded frames use too.

use super::episode::Episode;
use super::explore::trajectory;
use super::render::{render_into, stage_scene, Traversal};
use crate::error::{Error, Result};
use crate::io::fingerprint::Fingerprint;
use crate::rng::{key_of, normal, normal_f64};
use crate::scene::camera::CameraPose;
use crate::scene::frames::{Stage, StageFrames};
use rayon::prelude::*;
use std::path::Path;

pub use super::episode::{MAX_FRAMES, VISIBLE_PIXELS};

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
        depth: vec![0.0; cams.len() * w * h],
        rgb: vec![0; cams.len() * w * h * 3],
        ids: vec![0; cams.len() * w * h],
        poses: cams
            .iter()
            .enumerate()
            .map(|(f, c)| noisy_pose(e, stage, f, c).matrix())
            .collect(),
    };
    // Each frame rendered into its slices of the stage's buffers.
    let frames = out
        .depth
        .chunks_mut(w * h)
        .zip(out.rgb.chunks_mut(w * h * 3))
        .zip(out.ids.chunks_mut(w * h));
    for (cam, ((depth, rgb), ids)) in cams.iter().zip(frames) {
        render_into(
            &scene,
            &e.intrinsics,
            cam,
            Traversal::Tiles,
            depth,
            rgb,
            ids,
        );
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
    use crate::scene::camera::Intrinsics;
    use crate::sim::episode::Split;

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
            let l = b.local(p.map(|v| v as f64));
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
