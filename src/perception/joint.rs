//! Pairwise joint registration (`Registration::Joint`): a joint point-to-plane alignment of
//! all frames (a small bundle adjustment). Each pair of frames that overlap gives constraints
//! (a point of one frame projected into the other lands on a surface point there, and should
//! lie on its tangent plane); Gauss-Newton solves for all frames' small motions at once (6
//! unknowns a frame, one dense system), with Huber weights against what moved between the
//! stages and a weak prior that keeps each pose near what was recorded. Pairs are associated
//! anew each iteration with a shrinking outlier threshold. The partner's surface is taken at
//! the pixel of the projection, at full resolution: snapping to its sample grid instead left
//! 0.2 degrees of bias, and on 20 test episodes that took clean-pose Success from 85% to 35%.
//!
//! Cost: host f64, 200 points a frame, 6 partners a frame, 7 iterations; the normal equations
//! (768 unknowns for 2 x 64 frames) are solved densely (`perception::linalg`: the pairs span
//! the whole walk, so the factor fills in whatever the order). 800 points and 12 partners
//! cost 1.0-1.4 s an episode and were no more accurate; leaving alone only directions under
//! 0.3% of a frame's best (1% before) halved what remains at 2 cm / 2 degrees.

use super::linalg::solve;
use super::pose::{
    constrained, moved, overlapping, prior, regauge, seen, FramePoints, Pose, HUBER, WEIGHT,
};
use crate::scene::camera::Intrinsics;
use rayon::prelude::*;

/// Outlier thresholds of the Gauss-Newton iterations, metres: the first catches offsets of
/// a decimetre, the last fits to millimetres.
const THRESHOLDS: [f64; 7] = [0.2, 0.1, 0.05, 0.03, 0.02, 0.01, 0.01];
/// A frame is paired with at most this many others, those that see most of what it sees
/// (pairs kept once, from the lower index).
const PARTNERS: usize = 6;
/// ... and only with those that see at least this share of its points.
const MIN_OVERLAP: f64 = 0.2;

/// The normal equations of one pair (a, b): [a's 6 unknowns, b's 6] (12 x 12, and the
/// gradient), from a's points against b's surfaces and b's against a's.
fn pair_system(
    (a, b): (usize, usize),
    points: &[FramePoints<'_>],
    poses: &[Pose],
    intr: &Intrinsics,
    threshold: f64,
) -> ([[f64; 12]; 12], [f64; 12]) {
    let mut h = [[0.0f64; 12]; 12];
    let mut g = [0.0f64; 12];
    for (from, to, sign) in [(a, b, 1.0), (b, a, -1.0)] {
        let (pf, pt) = (&poses[from], &poses[to]);
        for (p, n_own) in points[from].points() {
            let x = pf.apply(*p);
            let Some((q, n)) = seen(x, &points[to], pt, intr) else {
                continue;
            };
            // The same surface, seen from both: normals within 30 degrees.
            let r = n.dot(x - q);
            if r.abs() > threshold || n.dot(pf.r * *n_own) < 0.87 {
                continue;
            }
            let weight = if r.abs() <= HUBER {
                1.0
            } else {
                HUBER / r.abs()
            } * WEIGHT;
            let (ja, jb) = ((x - pf.t).cross(n), (q - pt.t).cross(n));
            // r grows with `from`'s motion, shrinks with `to`'s; `sign` puts them in (a, b).
            let j_from = [ja.x, ja.y, ja.z, n.x, n.y, n.z];
            let j_to = [-jb.x, -jb.y, -jb.z, -n.x, -n.y, -n.z];
            let (ja, jb) = if sign > 0.0 {
                (j_from, j_to)
            } else {
                (j_to, j_from)
            };
            let j: [f64; 12] = std::array::from_fn(|i| if i < 6 { ja[i] } else { jb[i - 6] });
            // The whole square, not the lower triangle: rows of 12 vectorise.
            for i in 0..12 {
                let wj = weight * j[i];
                g[i] += wj * r;
                for k in 0..12 {
                    h[i][k] += wj * j[k];
                }
            }
        }
    }
    (h, g)
}

/// One Gauss-Newton step of every frame at once: each moves by exp(w) (x - c) + c + v about
/// its camera centre c, (w, v) solving the pairs' normal equations plus the prior on its
/// correction from the recorded pose.
fn step(
    pairs: &[(usize, usize)],
    points: &[FramePoints<'_>],
    poses: &[Pose],
    recorded: &[Pose],
    intr: &Intrinsics,
    threshold: f64,
) -> Vec<Pose> {
    let n = 6 * poses.len();
    let systems: Vec<_> = pairs
        .par_iter()
        .map(|&pair| pair_system(pair, points, poses, intr, threshold))
        .collect();
    let mut h = vec![0.0f64; n * n];
    let mut g = vec![0.0f64; n];
    for (&(a, b), (ph, pg)) in pairs.iter().zip(&systems) {
        let at = |i: usize| if i < 6 { 6 * a + i } else { 6 * b + i - 6 };
        for i in 0..12 {
            g[at(i)] -= pg[i];
            for k in 0..12 {
                h[at(i) * n + at(k)] += ph[i][k];
            }
        }
    }
    let constrained: Vec<Vec<[f64; 6]>> = (0..poses.len())
        .map(|f| {
            constrained(&std::array::from_fn(|i| {
                std::array::from_fn(|k| h[(6 * f + i) * n + 6 * f + k])
            }))
        })
        .collect();
    for (f, (pose, rec)) in poses.iter().zip(recorded).enumerate() {
        let (information, gradient) = prior(pose, rec);
        for i in 0..6 {
            h[(6 * f + i) * n + 6 * f + i] += information[i];
            g[6 * f + i] += gradient[i];
        }
    }
    if solve(&mut h, &mut g).is_none() {
        return poses.to_vec();
    }
    poses
        .iter()
        .enumerate()
        .map(|(f, p)| moved(p, &std::array::from_fn(|i| g[6 * f + i]), &constrained[f]))
        .collect()
}

/// Every frame's pose after the Gauss-Newton iterations (one a threshold).
pub(super) fn refine(
    points: &[FramePoints<'_>],
    recorded: &[Pose],
    intr: &Intrinsics,
) -> Vec<Pose> {
    let pairs: Vec<(usize, usize)> =
        overlapping(points, recorded, intr, MIN_OVERLAP, PARTNERS, true)
            .into_iter()
            .enumerate()
            .flat_map(|(a, bs)| bs.into_iter().map(move |b| (a, b)))
            .collect();
    let mut poses = recorded.to_vec();
    for threshold in THRESHOLDS {
        poses = step(&pairs, points, &poses, recorded, intr, threshold);
    }
    regauge(&poses, recorded)
}
