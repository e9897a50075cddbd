//! Frame-to-model registration (`Registration::Model`), as KinectFusion tracks: each frame's
//! pose refined against the surface fused from the other frames that see what it sees.
//!
//! The model is the truncated signed distance of those frames, evaluated where the frame's
//! points are rather than on a grid of voxels: at a world point x, each other frame j that
//! sees x on a surface (x projected into its image, at full resolution) gives the distance
//! n_j . (x - q_j) of x from its tangent plane there, and the model's distance is their mean
//! over the frames within the truncation (a TSDF voxel's value at x, with the point-to-plane
//! distance for the projective one), its gradient the mean of their normals. A frame's own
//! view is left out, so it cannot hold on to its own error. Each frame then takes one
//! Gauss-Newton step of 6 unknowns against the model of the others' present poses (all
//! frames at once, each alone: no joint system), with the Huber weights, the prior, the
//! constrained directions and the trust region of the joint registration
//! (`perception::pose`); the truncation shrinks as the pairwise outlier thresholds do.

use super::linalg::solve;
use super::pose::{
    constrained, moved, overlapping, prior, regauge, seen, FramePoints, Pose, HUBER, WEIGHT,
};
use crate::scene::camera::Intrinsics;
use glam::DVec3;
use rayon::prelude::*;

/// The model of a frame is fused from at most this many others, those that see most of what
/// it sees, and only from those that see at least `MIN_OVERLAP` of its points (16 and 13
/// iterations measured best of 8, 16 and 32 views and 13 or 30 iterations within the bound
/// of 0.3 s an episode; 32 views and 30 iterations come nearer the joint registration but
/// take 1.3-1.5 s).
const VIEWS: usize = 16;
const MIN_OVERLAP: f64 = 0.2;
/// The truncation of each iteration, metres (the joint registration's thresholds, the last
/// repeated: frames move towards the others' model a little at a time).
const TRUNCATIONS: [f64; 13] = [
    0.2, 0.1, 0.05, 0.03, 0.02, 0.01, 0.01, 0.01, 0.01, 0.01, 0.01, 0.01, 0.01,
];

/// The model's distance at a frame's point and its gradient: the mean over the model's
/// frames that see `x` on a surface facing as `normal` does (within 30 degrees) and within
/// `truncation` of it. None where no frame does.
fn model_at(
    x: DVec3,
    normal: DVec3,
    views: &[usize],
    points: &[FramePoints<'_>],
    poses: &[Pose],
    intr: &Intrinsics,
    truncation: f64,
) -> Option<(f64, DVec3)> {
    let (mut count, mut distance, mut gradient) = (0.0f64, 0.0f64, DVec3::ZERO);
    for &j in views {
        let Some((q, n)) = seen(x, &points[j], &poses[j], intr) else {
            continue;
        };
        let r = n.dot(x - q);
        if r.abs() > truncation || n.dot(normal) < 0.87 {
            continue;
        }
        count += 1.0;
        distance += r;
        gradient += n;
    }
    (count > 0.0).then(|| (distance / count, gradient * (1.0 / count)))
}

/// One Gauss-Newton step of frame `f` against the model of its `views` at their present
/// poses.
fn step_frame(
    f: usize,
    views: &[usize],
    points: &[FramePoints<'_>],
    poses: &[Pose],
    recorded: &Pose,
    intr: &Intrinsics,
    truncation: f64,
) -> Pose {
    let pose = &poses[f];
    let mut h = [[0.0f64; 6]; 6];
    let mut g = [0.0f64; 6];
    for (p, n_own) in points[f].points() {
        let x = pose.apply(*p);
        let Some((r, n)) = model_at(x, pose.r * *n_own, views, points, poses, intr, truncation)
        else {
            continue;
        };
        let weight = if r.abs() <= HUBER {
            1.0
        } else {
            HUBER / r.abs()
        } * WEIGHT;
        let turn = (x - pose.t).cross(n);
        let j = [turn.x, turn.y, turn.z, n.x, n.y, n.z];
        for i in 0..6 {
            let wj = weight * j[i];
            g[i] -= wj * r;
            for k in 0..6 {
                h[i][k] += wj * j[k];
            }
        }
    }
    let directions = constrained(&h);
    let (information, gradient) = prior(pose, recorded);
    let mut a: Vec<f64> = (0..36)
        .map(|i| {
            h[i / 6][i % 6]
                + if i / 6 == i % 6 {
                    information[i / 6]
                } else {
                    0.0
                }
        })
        .collect();
    let mut b: Vec<f64> = (0..6).map(|i| g[i] + gradient[i]).collect();
    if solve(&mut a, &mut b).is_none() {
        return *pose;
    }
    moved(pose, &std::array::from_fn(|i| b[i]), &directions)
}

/// Every frame's pose after the iterations against the model of the others.
pub(super) fn refine(
    points: &[FramePoints<'_>],
    recorded: &[Pose],
    intr: &Intrinsics,
) -> Vec<Pose> {
    let views = overlapping(points, recorded, intr, MIN_OVERLAP, VIEWS, false);
    let mut poses = recorded.to_vec();
    for truncation in TRUNCATIONS {
        poses = (0..poses.len())
            .into_par_iter()
            .map(|f| step_frame(f, &views[f], points, &poses, &recorded[f], intr, truncation))
            .collect();
    }
    regauge(&poses, recorded)
}
