//! Camera pose refinement before fusion (`--register`): every frame of both stages aligned
//! with every frame that sees the same surfaces, so that noisy recorded poses do not turn the
//! whole room into change. Differencing compares each point with what the other stage's
//! frames saw at its place; a frame whose pose is 1 degree off moves its surfaces 5 cm at
//! 3 m, wider than the margins, and a room of such frames differs everywhere.
//!
//! The method is a joint point-to-plane alignment (a small bundle adjustment): each frame is
//! sampled on a pixel grid with normals; each pair of frames that overlap gives constraints
//! (a point of one frame projected into the other lands on a surface point there, and should
//! lie on its tangent plane); Gauss-Newton solves for all frames' small motions at once
//! (6 unknowns a frame, one dense system), with Huber weights against what moved between the
//! stages and a weak prior that keeps each pose near what was recorded. Pairs are associated
//! anew each iteration with a shrinking outlier threshold, and at the end all frames are
//! moved as one body to where the recorded poses are on average (the constraints fix poses
//! relative to each other only). Registering each frame alone to a map of the others does not
//! work here: a frame's nearest neighbour is its twin in the other stage, so it copies its
//! twin's error. The partner's surface is taken at the pixel of the projection, at full
//! resolution: snapping to its sample grid instead left 0.2 degrees of bias, and on 20 test
//! episodes that took clean-pose Success from 85% to 35%.
//!
//! Cost: host f64, 200 points a frame, 6 partners a frame, 7 iterations; the normal equations
//! (768 unknowns for 2 x 64 frames) are solved densely (`perception::linalg`: the pairs span
//! the whole walk, so the factor fills in whatever the order). `unshuffle bench register`
//! times it and measures the poses against the truth; on 2 cores (AMD EPYC, AVX2) it takes
//! 0.21-0.28 s an episode at 224 x 224. 800 points and 12 partners cost 1.0-1.4 s and were no
//! more accurate; leaving alone only directions under 0.3% of a frame's best (1% before)
//! halved what remains at 2 cm / 2 degrees.
//!
//! Measured on three validation rooms (`bench register`, the poses moved as one body onto
//! the truth, which registration cannot know and differencing does not need): 1 cm / 1 degree
//! of noise (1.24 degrees and 15.3 mm off on average) is brought to 0.03 degrees and 1.9 mm,
//! 2 cm / 2 degrees (2.49 degrees, 30.7 mm) to 0.05 degrees and 4.4 mm; clean poses move by
//! 0.01 degrees and 0.6 mm.

use super::pose::{frame_points, FramePoints, Pose};
use super::{joint, track};
use crate::scene::camera::Intrinsics;
use crate::scene::frames::StageFrames;
use rayon::prelude::*;

pub use super::pose::{common_motion_removed, pose_error};

/// How the frames' poses are refined.
#[derive(Clone, Copy, Debug, Default, PartialEq, Eq, serde::Serialize, serde::Deserialize)]
#[serde(rename_all = "lowercase")]
pub enum Registration {
    /// Every frame against every frame that sees the same surfaces, in one joint system
    /// (`perception::joint`).
    #[default]
    Joint,
    /// Each frame against the surface fused from the others (`perception::track`).
    Model,
}

/// Refined camera-to-world poses of both stages' frames (`stages[s].poses`' order).
pub fn register(
    stages: [&StageFrames; 2],
    intr: &Intrinsics,
    how: Registration,
) -> [Vec<[[f32; 4]; 4]>; 2] {
    let frames: Vec<(usize, usize)> = (0..2)
        .flat_map(|s| (0..stages[s].frames).map(move |f| (s, f)))
        .collect();
    let points: Vec<FramePoints> = frames
        .par_iter()
        .map(|&(s, f)| frame_points(stages[s], f, intr))
        .collect();
    let recorded: Vec<Pose> = frames
        .iter()
        .map(|&(s, f)| Pose::from_matrix(&stages[s].poses[f]))
        .collect();
    let poses = match how {
        Registration::Joint => joint::refine(&points, &recorded, intr),
        Registration::Model => track::refine(&points, &recorded, intr),
    };
    let mut out = [Vec::new(), Vec::new()];
    for (&(s, _), pose) in frames.iter().zip(&poses) {
        out[s].push(pose.matrix());
    }
    out
}
