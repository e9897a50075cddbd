//! Placement from a matched pair of components: the rigid motion (a yaw about +y and a shift)
//! that carries the shuffled side's points onto the goal side's, by point-to-point ICP from
//! eight starting yaws, with the worst fifth of the correspondences trimmed each iteration.
//! Executing a move applies it to the picked object's own box (centre and yaw), so the bias of
//! a component mean (the centre of what the cameras saw, a few centimetres off the box centre)
//! cancels where both stages saw the object alike.

use crate::scene::geometry::{turn, OrientedBox};
use crate::tokens::{TokenBatch, PLACEMENT_POINTS};
use glam::DVec3;
use serde::{Deserialize, Serialize};

/// x -> rotate(yaw, x) + shift, with `OrientedBox::rotate`'s convention (+yaw turns +z towards
/// +x), so a box's yaw grows by `yaw`.
#[derive(Clone, Copy, Debug, PartialEq, Serialize, Deserialize)]
pub struct Alignment {
    /// Degrees.
    pub yaw: f64,
    pub shift: [f64; 3],
    /// Root mean square distance of the kept correspondences, metres, as the last ICP
    /// iteration measured them (before its update, when the iterations ran out).
    pub residual: f64,
}

/// An alignment whose residual is over this is a failure (the SPEC rule places instead).
pub const MAX_RESIDUAL: f64 = 0.02;
/// Fewer distinct points than this on either side: no alignment.
const MIN_POINTS: usize = 8;
/// Starting yaws, evenly spaced; iterations from each, and for the best of them.
const STARTS: usize = 8;
const ITERATIONS: usize = 20;
const REFINE: usize = 100;
/// Share of correspondences kept (the nearest ones).
const KEEP: f64 = 0.8;

impl Alignment {
    pub fn apply(&self, p: [f64; 3]) -> [f64; 3] {
        let r = turn(self.yaw, p);
        std::array::from_fn(|a| r[a] + self.shift[a])
    }

    /// `b` carried by the motion: its centre moved, its yaw turned.
    pub fn apply_box(&self, b: &OrientedBox) -> OrientedBox {
        OrientedBox {
            center: self.apply(b.center),
            yaw: (b.yaw + self.yaw).rem_euclid(360.0),
            size: b.size,
        }
    }
}

fn mean(points: &[[f64; 3]]) -> [f64; 3] {
    let n = points.len().max(1) as f64;
    (points.iter().copied().map(DVec3::from).sum::<DVec3>() / n).to_array()
}

/// The squared distance of two points.
fn d2(a: [f64; 3], b: [f64; 3]) -> f64 {
    DVec3::from(a).distance_squared(b.into())
}

/// The yaw-only rigid motion that best carries `from` onto the paired `to` (least squares):
/// the 2D Procrustes rotation in the floor plane and the centroids' difference.
fn fit(from: &[[f64; 3]], to: &[[f64; 3]]) -> ([f64; 3], f64) {
    let (pf, pt) = (mean(from), mean(to));
    let (mut dot, mut cross) = (0.0, 0.0);
    for (p, q) in from.iter().zip(to) {
        let (px, pz, qx, qz) = (p[0] - pf[0], p[2] - pf[2], q[0] - pt[0], q[2] - pt[2]);
        dot += px * qx + pz * qz;
        cross += px * qz - pz * qx;
    }
    // `turn` rotates (x, z) by -yaw in the usual counter-clockwise sense.
    let yaw = -cross.atan2(dot).to_degrees();
    let r = turn(yaw, pf);
    (std::array::from_fn(|a| pt[a] - r[a]), yaw)
}

/// Aligns `from` (shuffled side) onto `to` (goal side); `None` when either has too few distinct
/// points or the best residual is over `MAX_RESIDUAL`.
pub fn align(from: &[[f64; 3]], to: &[[f64; 3]]) -> Option<Alignment> {
    let distinct = |p: &[[f64; 3]]| {
        let mut v: Vec<[u64; 3]> = p.iter().map(|q| q.map(f64::to_bits)).collect();
        v.sort_unstable();
        v.dedup();
        v.len()
    };
    if distinct(from) < MIN_POINTS || distinct(to) < MIN_POINTS {
        return None;
    }
    let (cf, ct) = (mean(from), mean(to));
    let keep = ((from.len() as f64 * KEEP).ceil() as usize).max(1);
    // From each start, the best of them refined further.
    let best = (0..STARTS)
        .map(|k| {
            let yaw = k as f64 * 360.0 / STARTS as f64;
            let r = turn(yaw, cf);
            let start = Alignment {
                yaw,
                shift: std::array::from_fn(|a| ct[a] - r[a]),
                residual: f64::INFINITY,
            };
            icp(from, to, start, keep, ITERATIONS)
        })
        .min_by(|a, b| a.residual.total_cmp(&b.residual))
        .map(|a| icp(from, to, a, keep, REFINE))?;
    (best.residual <= MAX_RESIDUAL).then_some(Alignment {
        yaw: best.yaw.rem_euclid(360.0),
        ..best
    })
}

/// Up to `iterations` of trimmed point-to-point ICP from `a`.
fn icp(
    from: &[[f64; 3]],
    to: &[[f64; 3]],
    mut a: Alignment,
    keep: usize,
    iterations: usize,
) -> Alignment {
    for _ in 0..iterations {
        // Each moved point with its nearest goal-side point, the nearest `keep` of them.
        let mut pairs: Vec<(f64, usize, usize)> = from
            .iter()
            .enumerate()
            .map(|(i, p)| {
                let m = a.apply(*p);
                let (j, d) = to
                    .iter()
                    .enumerate()
                    .map(|(j, q)| (j, d2(m, *q)))
                    .fold((0, f64::INFINITY), |b, c| if c.1 < b.1 { c } else { b });
                (d, i, j)
            })
            .collect();
        pairs.sort_by(|x, y| x.0.total_cmp(&y.0).then(x.1.cmp(&y.1)));
        pairs.truncate(keep);
        let residual = (pairs.iter().map(|p| p.0).sum::<f64>() / keep as f64).sqrt();
        let converged = (a.residual - residual).abs() < 1e-9;
        a.residual = residual;
        if converged {
            break;
        }
        let src: Vec<[f64; 3]> = pairs.iter().map(|p| from[p.1]).collect();
        let dst: Vec<[f64; 3]> = pairs.iter().map(|p| to[p.2]).collect();
        (a.shift, a.yaw) = fit(&src, &dst);
    }
    a
}

/// The stored points of real token `i` on `side` (0 goal / context, 1 shuffled / query) of
/// episode `e`, when the token set has them.
pub fn token_points(batch: &TokenBatch, e: usize, side: usize, i: usize) -> Option<Vec<[f64; 3]>> {
    let points = batch.points.as_ref()?;
    let (n, mask, first) = if side == 0 {
        (
            batch.context_tokens,
            &batch.context_mask,
            batch.query_tokens,
        )
    } else {
        (batch.query_tokens, &batch.query_mask, 0)
    };
    let slot = (0..n).filter(|&k| mask[e * n + k] == 1).nth(i)?;
    let per_episode = (batch.query_tokens + batch.context_tokens) * PLACEMENT_POINTS * 3;
    let base = e * per_episode + (first + slot) * PLACEMENT_POINTS * 3;
    Some(
        points[base..base + PLACEMENT_POINTS * 3]
            .chunks(3)
            .map(|p| [p[0] as f64, p[1] as f64, p[2] as f64])
            .collect(),
    )
}

/// The alignment of query `i` onto context `j` of episode `e`.
pub fn align_pair(batch: &TokenBatch, e: usize, i: usize, j: usize) -> Option<Alignment> {
    align(
        &token_points(batch, e, 1, i)?,
        &token_points(batch, e, 0, j)?,
    )
}

#[cfg(test)]
mod tests {
    use super::*;

    /// `n` points on the faces of a box that a camera above and at -z sees (top, -z side, -x
    /// side), drawn by `salt`'s sequence in proportion to the faces' areas.
    fn seen_faces(b: &OrientedBox, n: usize, salt: u64) -> Vec<[f64; 3]> {
        let s = b.size;
        let areas = [s[0] * s[2], s[0] * s[1], s[1] * s[2]];
        let total: f64 = areas.iter().sum();
        let mut state = salt.wrapping_mul(0x9E37_79B9_7F4A_7C15) | 1;
        let mut uniform = move || {
            state ^= state << 13;
            state ^= state >> 7;
            state ^= state << 17;
            (state >> 11) as f64 / (1u64 << 53) as f64 - 0.5
        };
        (0..n)
            .map(|_| {
                let pick = (uniform() + 0.5) * total;
                let (u, v) = (uniform(), uniform());
                let local = if pick < areas[0] {
                    [u, 0.5, v]
                } else if pick < areas[0] + areas[1] {
                    [u, v, -0.5]
                } else {
                    [-0.5, u, v]
                };
                let r = b.rotate(std::array::from_fn(|a| local[a] * s[a]));
                std::array::from_fn(|a| b.center[a] + r[a])
            })
            .collect()
    }

    #[test]
    fn a_moved_and_turned_box_is_recovered() {
        let start = OrientedBox {
            center: [1.0, 0.8, 2.0],
            yaw: 20.0,
            size: [0.3, 0.06, 0.12],
        };
        let moves = [
            (0.0, [0.5, 0.0, -0.3]),
            (35.0, [-1.2, 0.1, 0.4]),
            (160.0, [0.0, -0.2, 2.0]),
        ];
        for (k, (yaw, shift)) in moves.into_iter().enumerate() {
            let truth = Alignment {
                yaw,
                shift,
                residual: 0.0,
            };
            let goal = truth.apply_box(&start);
            // Different points of the same faces on the two sides, as two stages see them.
            let from = seen_faces(&start, PLACEMENT_POINTS, 2 * k as u64 + 1);
            let to = seen_faces(&goal, PLACEMENT_POINTS, 2 * k as u64 + 2);
            let a = align(&from, &to).expect("aligned");
            let end = a.apply_box(&start);
            // Within a centimetre and 3 degrees (the points are a few centimetres apart); a
            // box is the same box turned half a turn.
            assert!(
                d2(end.center, goal.center).sqrt() < 0.01,
                "{a:?} {end:?} {goal:?}"
            );
            let dyaw = (end.yaw - goal.yaw).rem_euclid(180.0);
            assert!(dyaw.min(180.0 - dyaw) < 3.0, "{a:?} {end:?} {goal:?}");
        }
    }

    #[test]
    fn unlike_point_sets_and_too_few_points_are_not_aligned() {
        let line: Vec<[f64; 3]> = (0..40).map(|i| [i as f64 * 0.01, 0.0, 0.0]).collect();
        let blob: Vec<[f64; 3]> = (0..40)
            .map(|i| {
                let t = i as f64 * 0.7;
                [0.3 * t.cos(), 0.2 * (t * 1.3).sin(), 0.3 * t.sin()]
            })
            .collect();
        assert_eq!(align(&line, &blob), None);
        assert_eq!(align(&line[..5], &line[..5]), None);
    }
}
