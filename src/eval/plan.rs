//! Plans and their execution in the simulator (SPEC section 8).

use crate::sim::episode::Episode;
use crate::sim::geometry::{angle_between_yaws, OrientedBox};
use crate::sim::room::Surface;
use serde::{Deserialize, Serialize};

/// Where a method says one shuffled-side component belongs.
#[derive(Clone, Copy, Debug, PartialEq, Serialize, Deserialize)]
pub struct Prediction {
    /// The component's mean mu_i (where the object is now), metres.
    pub from: [f64; 3],
    /// The predicted goal-side mean mu~_i and covariance Sigma~_i.
    pub to: [f64; 3],
    pub to_covariance: [[f64; 3]; 3],
    /// 0..1; baselines that pair deterministically give 1.
    pub confidence: f64,
}

/// The thresholds of planning and execution (chosen on the validation split).
#[derive(Clone, Copy, Debug, PartialEq, Serialize, Deserialize)]
pub struct PlanParams {
    /// Moves shorter than this (|mu~ - mu|, metres) are not made.
    pub move_threshold: f64,
    /// Predictions less confident than this are not acted on.
    pub min_confidence: f64,
    /// How far from mu_i the object picked may be, metres.
    pub pick_radius: f64,
}

/// Chosen on 200 validation episodes (README, "Results"): of move thresholds 0.05 / 0.1 / 0.2 m
/// and confidences 0.1 / 0.3 / 0.5, the smallest of each gave the shipped model the highest
/// Success and Fixed Strict.
impl Default for PlanParams {
    fn default() -> Self {
        Self {
            move_threshold: 0.05,
            min_confidence: 0.1,
            pick_radius: 0.3,
        }
    }
}

/// One move of a plan and what execution made of it.
#[derive(Clone, Debug, PartialEq, Serialize)]
pub struct Move {
    pub from: [f64; 3],
    pub to: [f64; 3],
    /// The yaw to place with (the current one unless Sigma~'s floor-plane part is elongated).
    pub yaw: Option<f64>,
    pub confidence: f64,
    /// The object moved (index into the episode's objects), or `None` when nothing was within
    /// the pick radius, the object was already moved, or no free spot was found.
    pub object: Option<usize>,
    pub placed: Option<OrientedBox>,
}

/// The planned moves of an episode: predictions far enough and confident enough, in order of
/// descending confidence (then query order).
pub fn plan(predictions: &[Prediction], p: &PlanParams) -> Vec<Prediction> {
    let mut moves: Vec<Prediction> = predictions
        .iter()
        .filter(|q| {
            let d = (0..3)
                .map(|a| (q.to[a] - q.from[a]).powi(2))
                .sum::<f64>()
                .sqrt();
            d > p.move_threshold && q.confidence >= p.min_confidence
        })
        .copied()
        .collect();
    moves.sort_by(|a, b| b.confidence.total_cmp(&a.confidence));
    moves
}

/// The yaw for an object of `size` at current yaw `yaw` under SPEC's rule: when the floor-plane
/// (x, z) part of `cov` has lambda_max / lambda_min > 1.2, the longer floor-plane side goes
/// along its major axis (of the two such yaws, the nearer the current one).
pub fn placement_yaw(cov: &[[f64; 3]; 3], size: [f64; 3], yaw: f64) -> f64 {
    let (a, b, c) = (cov[0][0], cov[0][2], cov[2][2]);
    let mid = 0.5 * (a + c);
    let r = (0.25 * (a - c).powi(2) + b * b).sqrt();
    let (hi, lo) = (mid + r, mid - r);
    if !(lo > 0.0 && hi / lo > 1.2) {
        return yaw;
    }
    // Major axis angle from +x towards +z. Local x points at -yaw, local z at 90 - yaw.
    let theta = 0.5 * (2.0 * b).atan2(a - c).to_degrees();
    let base = if size[0] >= size[2] {
        -theta
    } else {
        90.0 - theta
    };
    [base, base + 180.0]
        .into_iter()
        .map(|y| y.rem_euclid(360.0))
        .min_by(|x, y| angle_between_yaws(*x, yaw).total_cmp(&angle_between_yaws(*y, yaw)))
        .unwrap_or(yaw)
}

fn contains_point(s: &Surface, x: f64, z: f64) -> bool {
    let (sn, cs) = s.rect.yaw.to_radians().sin_cos();
    let (dx, dz) = (x - s.rect.center[0], z - s.rect.center[2]);
    let (lx, lz) = (dx * cs - dz * sn, dx * sn + dz * cs);
    lx.abs() <= 0.5 * s.rect.size[0] && lz.abs() <= 0.5 * s.rect.size[2]
}

/// Executes `moves` (already in order) on the episode's shuffled state; returns every object's
/// end pose and the moves as executed.
pub fn execute(e: &Episode, moves: &[Prediction], p: &PlanParams) -> (Vec<OrientedBox>, Vec<Move>) {
    let room = &e.room;
    let mut poses: Vec<OrientedBox> = e.objects.iter().map(|o| o.start.oriented_box()).collect();
    let mut moved = vec![false; poses.len()];
    let solids: Vec<OrientedBox> = room
        .receptacles
        .iter()
        .flat_map(|r| r.parts.iter().copied())
        .chain(room.walls.iter().copied())
        .collect();
    let mut done = Vec::with_capacity(moves.len());
    for m in moves {
        let dist = |b: &OrientedBox| {
            (0..3)
                .map(|a| (b.center[a] - m.from[a]).powi(2))
                .sum::<f64>()
                .sqrt()
        };
        let pick = (0..poses.len())
            .filter(|&k| !moved[k] && dist(&poses[k]) <= p.pick_radius)
            .min_by(|&a, &b| dist(&poses[a]).total_cmp(&dist(&poses[b])));
        let mut record = Move {
            from: m.from,
            to: m.to,
            yaw: None,
            confidence: m.confidence,
            object: pick,
            placed: None,
        };
        if let Some(k) = pick {
            let cur = poses[k];
            let yaw = placement_yaw(&m.to_covariance, cur.size, cur.yaw);
            record.yaw = Some(yaw);
            let h = cur.size[1];
            // The highest surface under mu~ whose top is not above mu~'s bottom + 5 cm; the
            // floor when none is.
            let limit = m.to[1] - 0.5 * h + 0.05;
            let surface = room
                .surfaces
                .iter()
                .filter(|s| {
                    s.y() <= limit && s.clearance >= h && contains_point(s, m.to[0], m.to[2])
                })
                .max_by(|a, b| a.y().total_cmp(&b.y()));
            let base = surface.map_or(0.0, Surface::y);
            let free = |b: &OrientedBox| {
                surface.is_none_or(|s| s.holds(b, 0.0))
                    && b.footprint()
                        .iter()
                        .all(|&q| room.regions.iter().any(|r| r.contains(q, 0.0)))
                    && !solids.iter().any(|o| o.intersects(b, 1e-6))
                    && !poses
                        .iter()
                        .enumerate()
                        .any(|(j, o)| j != k && o.intersects(b, 1e-6))
            };
            // Nudged to the nearest free spot: rings of 2 cm out to 30 cm, 16 directions each.
            let spot = (0..=15).find_map(|ring| {
                let r = ring as f64 * 0.02;
                let dirs = if ring == 0 { 1 } else { 16 };
                (0..dirs).find_map(|d| {
                    let a = d as f64 * std::f64::consts::TAU / 16.0;
                    let b = OrientedBox {
                        center: [m.to[0] + r * a.cos(), base + 0.5 * h, m.to[2] + r * a.sin()],
                        yaw,
                        size: cur.size,
                    };
                    free(&b).then_some(b)
                })
            });
            match spot {
                Some(b) => {
                    poses[k] = b;
                    moved[k] = true;
                    record.placed = Some(b);
                }
                None => record.object = None,
            }
        }
        done.push(record);
    }
    (poses, done)
}

#[cfg(test)]
mod tests {
    use super::*;
    use crate::eval::metrics::score;
    use crate::sim::episode::{Intrinsics, Split};

    #[test]
    fn elongated_covariances_turn_the_long_side_along_their_major_axis() {
        // Variance along x: a box longer in x keeps yaw 0 (or 180); longer in z turns 90.
        let along_x = [[0.04, 0.0, 0.0], [0.0, 0.01, 0.0], [0.0, 0.0, 0.01]];
        assert!(angle_between_yaws(placement_yaw(&along_x, [0.3, 0.1, 0.1], 10.0), 0.0) < 1e-9);
        let y = placement_yaw(&along_x, [0.1, 0.1, 0.3], 80.0);
        assert!((y - 90.0).abs() < 1e-9 || (y - 270.0).abs() < 1e-9, "{y}");
        // Round in the floor plane: the yaw stays.
        let round = [[0.02, 0.0, 0.0], [0.0, 0.5, 0.0], [0.0, 0.0, 0.021]];
        assert_eq!(placement_yaw(&round, [0.3, 0.1, 0.1], 33.0), 33.0);
        // The placed box's long side really lies along the axis.
        let diag = [
            [0.025, 0.015, 0.015],
            [0.015, 0.01, 0.0],
            [0.015, 0.0, 0.025],
        ];
        let yaw = placement_yaw(&diag, [0.4, 0.1, 0.1], 0.0);
        let b = OrientedBox {
            center: [0.0; 3],
            yaw,
            size: [0.4, 0.1, 0.1],
        };
        let x = b.rotate([1.0, 0.0, 0.0]);
        assert!(
            (x[0].abs() - x[2].abs()).abs() < 1e-9 && x[0] * x[2] > 0.0,
            "{x:?}"
        );
    }

    #[test]
    fn a_perfect_plan_restores_the_goal_and_a_wrong_pick_is_refused() {
        let e = Episode::generate(Split::Val, 1, 4, false, Intrinsics::with_fov(64, 64, 90.0));
        let preds: Vec<Prediction> = e
            .moved
            .iter()
            .map(|&k| Prediction {
                from: e.objects[k].start.center,
                to: e.objects[k].goal.center,
                to_covariance: [[1e-3, 0.0, 0.0], [0.0, 1e-3, 0.0], [0.0, 0.0, 1e-3]],
                confidence: 1.0,
            })
            .collect();
        let p = PlanParams::default();
        let (end, moves) = execute(&e, &plan(&preds, &p), &p);
        assert!(moves.iter().all(|m| m.object.is_some()), "{moves:?}");
        let goal: Vec<OrientedBox> = e.objects.iter().map(|o| o.goal.oriented_box()).collect();
        let start: Vec<OrientedBox> = e.objects.iter().map(|o| o.start.oriented_box()).collect();
        // Round covariances keep the shuffled yaw, so a turned object is not fully fixed;
        // every moved object is at its goal position on its goal surface.
        for &k in &e.moved {
            let d: f64 = (0..3)
                .map(|a| (end[k].center[a] - goal[k].center[a]).powi(2))
                .sum::<f64>()
                .sqrt();
            assert!(d < 0.02, "{} ends {d} m from its goal", e.objects[k].name);
        }
        let m = score(&goal, &start, &end);
        assert!(m.fixed_strict > 0.0 && m.energy.unwrap() < 0.5, "{m:?}");
        // Nothing within the pick radius: nothing moves.
        let far = [Prediction {
            from: [-5.0, 0.0, -5.0],
            ..preds[0]
        }];
        let (end2, moves2) = execute(&e, &far, &p);
        assert_eq!(end2, start);
        assert_eq!(moves2[0].object, None);
    }
}
