//! The hard conditions of the results issue (`eval --condition`, `perceive --condition`): each
//! changes the observations of the episodes before perception (the exploration budget, depth
//! noise, camera pose noise, the unshuffle walk's exposure, colour noise) and how perception
//! treats them (pose registration), so `eval`'s rows are paired with every other condition's
//! and `perceive` makes a training set of each.

use crate::error::{Error, Result};
use crate::perception::pipeline::Record;
use crate::rng::{key_of, philox4x32_10};
use crate::scene::frames::{Stage, StageFrames};
use crate::sim::episode::{Episode, PoseNoise, MAX_FRAMES};
use rayon::prelude::*;
use std::path::Path;

/// What a condition changes; `None` keeps the episode's (or the command line's) own.
#[derive(Clone, Copy, Debug, Default, PartialEq)]
pub struct Condition {
    /// Frames per stage: the first N of the coverage trajectory.
    pub frames: Option<usize>,
    /// Gaussian depth noise, metres (perception's margins grow with it, as `--depth-noise`).
    pub depth_noise: Option<f64>,
    /// Camera pose noise on the poses perception is given.
    pub pose_noise: Option<PoseNoise>,
    /// Pose registration before fusion (`--register`; off keeps the command line's).
    pub register: bool,
    /// The unshuffle stage's colours times this gain (a camera's exposure changed between
    /// the two walks), rounded and clamped to 0..255.
    pub exposure: Option<f64>,
    /// Uniform colour noise of at most this many levels (0..255) on every channel of every
    /// pixel of both stages.
    pub colour_noise: Option<u32>,
}

/// `clean`, or `+`-joined parts: `frames=N`, `depth=METRES`, `pose=POSITION_M,YAW_DEG,
/// HORIZON_DEG`, `register`, `exposure=GAIN`, `colour-noise=LEVELS`. `clean` is no change at
/// all: the episodes as they were made and the command line's perception.
impl std::str::FromStr for Condition {
    type Err = String;

    fn from_str(text: &str) -> std::result::Result<Self, String> {
        let mut c = Condition::default();
        if text.trim() == "clean" {
            return Ok(c);
        }
        for part in text.split('+').map(str::trim) {
            let (key, value) = part.split_once('=').unwrap_or((part, ""));
            let bad = |msg: &str| format!("{part:?} in condition {text:?}: {msg}");
            match key {
                "frames" => {
                    let n: usize = value.parse().map_err(|e| bad(&format!("{e}")))?;
                    if !(1..=MAX_FRAMES).contains(&n) {
                        return Err(bad(&format!("frames must be 1 to {MAX_FRAMES}")));
                    }
                    c.frames = Some(n);
                }
                "depth" => {
                    let d: f64 = value.parse().map_err(|e| bad(&format!("{e}")))?;
                    if !(d.is_finite() && (0.0..=1.0).contains(&d)) {
                        return Err(bad("depth noise must be 0 to 1 m"));
                    }
                    c.depth_noise = Some(d);
                }
                "pose" => c.pose_noise = Some(value.parse().map_err(|e: String| bad(&e))?),
                "register" if value.is_empty() => c.register = true,
                "exposure" => {
                    let g: f64 = value.parse().map_err(|e| bad(&format!("{e}")))?;
                    if !(g.is_finite() && (0.1..=10.0).contains(&g)) {
                        return Err(bad("exposure must be a gain of 0.1 to 10"));
                    }
                    c.exposure = Some(g);
                }
                "colour-noise" => {
                    let n: u32 = value.parse().map_err(|e| bad(&format!("{e}")))?;
                    if n > 255 {
                        return Err(bad("colour noise must be 0 to 255 levels"));
                    }
                    c.colour_noise = Some(n);
                }
                _ => {
                    return Err(bad(
                        "expected clean, or frames=N, depth=M, pose=P,Y,H, register, \
                         exposure=G, colour-noise=N joined by +",
                    ))
                }
            }
        }
        Ok(c)
    }
}

impl std::fmt::Display for Condition {
    fn fmt(&self, f: &mut std::fmt::Formatter<'_>) -> std::fmt::Result {
        let mut parts = Vec::new();
        if let Some(n) = self.frames {
            parts.push(format!("frames={n}"));
        }
        if let Some(d) = self.depth_noise {
            parts.push(format!("depth={d}"));
        }
        if let Some(p) = self.pose_noise {
            parts.push(format!("pose={},{},{}", p.position, p.yaw, p.horizon));
        }
        if self.register {
            parts.push("register".into());
        }
        if let Some(g) = self.exposure {
            parts.push(format!("exposure={g}"));
        }
        if let Some(n) = self.colour_noise {
            parts.push(format!("colour-noise={n}"));
        }
        if parts.is_empty() {
            return write!(f, "clean");
        }
        write!(f, "{}", parts.join("+"))
    }
}

impl Condition {
    /// `record` (perception's settings and the frames' depth noise) under this condition: its
    /// depth noise, with the margins' share of it as `--depth-noise` gives, and registration
    /// added.
    pub fn record(&self, record: &Record) -> Record {
        let mut out = *record;
        if let Some(d) = self.depth_noise {
            out.depth_noise = d;
            out.settings.diff.depth_noise = d as f32;
        }
        out.settings.register |= self.register;
        out
    }

    /// Whether the condition changes the episodes' observations (not only perception).
    fn observes(&self) -> bool {
        self.frames.is_some() || self.pose_noise.is_some()
    }

    /// Episode `e` (read from `dir`) as observed under this condition. Frames stored on disk
    /// (`gen --frames`) were rendered and posed once and cannot be observed otherwise: refused.
    pub fn observe(&self, dir: &Path, e: &mut Episode) -> Result<()> {
        if !self.observes() {
            return Ok(());
        }
        if [Stage::Walkthrough, Stage::Unshuffle]
            .iter()
            .any(|s| dir.join(s.dir_name()).join("depth.npy").exists())
        {
            return Err(Error::InvalidConfig(format!(
                "condition {self}: {} holds its frames (gen --frames); the exploration budget \
                 and pose noise apply to rendered frames only",
                dir.display()
            )));
        }
        if let Some(n) = self.frames {
            e.observation.frames_per_stage = n;
        }
        if let Some(p) = self.pose_noise {
            e.observation.pose_noise = p;
        }
        Ok(())
    }

    /// Episode `e`'s `stage` frames with the condition's photometric changes: the exposure
    /// gain on the unshuffle stage, then the colour noise on both (drawn from Philox keyed by
    /// the episode's seed, so every method and run sees the same frames).
    pub fn photometric(&self, e: &Episode, stage: Stage, frames: &mut StageFrames) {
        let gain = self.exposure.filter(|_| stage == Stage::Unshuffle);
        let noise = self.colour_noise.filter(|&n| n > 0);
        if gain.is_none() && noise.is_none() {
            return;
        }
        let key = key_of(e.seed);
        frames
            .rgb
            .par_chunks_mut(3)
            .enumerate()
            .for_each(|(px, rgb)| {
                let draw = noise.map(|_| philox4x32_10([px as u32, stage as u32, 0, 17], key));
                for (c, v) in rgb.iter_mut().enumerate() {
                    let mut x = *v as f64;
                    if let Some(g) = gain {
                        x = (x * g).round();
                    }
                    if let (Some(n), Some(d)) = (noise, draw) {
                        x += (d[c] % (2 * n + 1)) as f64 - n as f64;
                    }
                    *v = x.clamp(0.0, 255.0) as u8;
                }
            });
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    /// Exposure scales the unshuffle stage alone; colour noise stays within its levels, is the
    /// same on every call and differs between the stages.
    #[test]
    fn photometric_changes_follow_their_condition() {
        use crate::scene::camera::Intrinsics;
        use crate::sim::episode::Split;
        let e = Episode::generate(Split::Val, 0, 0, false, Intrinsics::with_fov(8, 8, 90.0));
        let frames = |v: u8| StageFrames {
            frames: 2,
            height: 8,
            width: 8,
            depth: vec![1.0; 128],
            rgb: vec![v; 128 * 3],
            ids: vec![0; 128],
            poses: vec![[[0.0; 4]; 4]; 2],
        };
        let dark: Condition = "exposure=0.8".parse().unwrap();
        let mut f = frames(101);
        dark.photometric(&e, Stage::Unshuffle, &mut f);
        assert!(
            f.rgb.iter().all(|&v| v == 81),
            "101 x 0.8 = 80.8 rounds to 81"
        );
        let mut f = frames(101);
        dark.photometric(&e, Stage::Walkthrough, &mut f);
        assert_eq!(f, frames(101));
        let bright: Condition = "exposure=1.25".parse().unwrap();
        let mut f = frames(250);
        bright.photometric(&e, Stage::Unshuffle, &mut f);
        assert!(f.rgb.iter().all(|&v| v == 255), "clamped");
        let noisy: Condition = "colour-noise=20".parse().unwrap();
        let run = |stage| {
            let mut f = frames(128);
            noisy.photometric(&e, stage, &mut f);
            f.rgb
        };
        let w = run(Stage::Walkthrough);
        assert_eq!(w, run(Stage::Walkthrough));
        assert_ne!(w, run(Stage::Unshuffle));
        assert!(w.iter().all(|&v| (108..=148).contains(&v)));
        let spread = w.iter().map(|&v| (v as f64 - 128.0).abs()).sum::<f64>() / w.len() as f64;
        // Uniform on -20..=20: a mean distance of 420 / 41 = 10.2 levels.
        assert!((8.0..12.5).contains(&spread), "{spread}");
    }

    #[test]
    fn conditions_parse_print_and_refuse_bad_parts() {
        for text in [
            "clean",
            "frames=16",
            "depth=0.02",
            "pose=0.01,1,1+register",
            "frames=32+depth=0.01",
            "exposure=0.8",
            "exposure=1.25+colour-noise=20",
        ] {
            let c: Condition = text.parse().unwrap();
            assert_eq!(c.to_string(), text);
        }
        let c: Condition = "pose=0.02,2,2+register".parse().unwrap();
        assert_eq!(c.pose_noise.unwrap().yaw, 2.0);
        assert!(c.register);
        for bad in [
            "frames=0",
            "frames=65",
            "depth=-1",
            "depth=nan",
            "pose=1,2",
            "noise=3",
            "register=1",
            "exposure=0",
            "exposure=inf",
            "colour-noise=-3",
            "colour-noise=300",
            "",
        ] {
            let err = bad.parse::<Condition>().unwrap_err();
            assert!(err.contains(bad) || bad.is_empty(), "{bad}: {err}");
        }
    }
}
