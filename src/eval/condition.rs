//! The hard conditions of the results issue as one `eval` invocation: each condition changes
//! the observations of the same episodes before perception (the exploration budget, depth
//! noise, camera pose noise) and how perception treats them (pose registration), so its rows
//! are paired with every other condition's.

use crate::error::{Error, Result};
use crate::scene::frames::Stage;
use crate::sim::episode::{Episode, PoseNoise, MAX_FRAMES};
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
}

/// `clean`, or `+`-joined parts: `frames=N`, `depth=METRES`, `pose=POSITION_M,YAW_DEG,
/// HORIZON_DEG`, `register`. `clean` is no change at all: the episodes as they were made
/// and the command line's perception.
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
                _ => {
                    return Err(bad(
                        "expected clean, or frames=N, depth=M, pose=P,Y,H, register joined by +",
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
        if parts.is_empty() {
            return write!(f, "clean");
        }
        write!(f, "{}", parts.join("+"))
    }
}

impl Condition {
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
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn conditions_parse_print_and_refuse_bad_parts() {
        for text in [
            "clean",
            "frames=16",
            "depth=0.02",
            "pose=0.01,1,1+register",
            "frames=32+depth=0.01",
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
            "",
        ] {
            let err = bad.parse::<Condition>().unwrap_err();
            assert!(err.contains(bad) || bad.is_empty(), "{bad}: {err}");
        }
    }
}
