//! From the sampler's output to a plan, and a plan's execution in the simulator (SPEC section
//! 8): predictions (where each shuffled-side component belongs, with a confidence and a
//! placement), the plan (the predictions worth acting on, and the openness actions) and its
//! execution, openness actions first, then the moves.

pub mod align;
pub mod assign;
pub mod predict;
pub mod recorded;

pub use predict::{infer, nearest_partners, paired, predictions, Plan};

use crate::sim::episode::{Episode, Pose, Stage};
use crate::sim::geometry::{angle_between_yaws, OrientedBox};
use crate::sim::room::{Motion, Surface};
pub use crate::tokens::OpennessAction;
use align::Alignment;
use serde::{Deserialize, Serialize};

/// Where a method says one shuffled-side component belongs.
#[derive(Clone, Copy, Debug, PartialEq, Serialize, Deserialize)]
pub struct Prediction {
    /// The component's mean mu_i (where the object is now), metres.
    pub from: [f64; 3],
    /// The predicted goal-side mean mu~_i and covariance Sigma~_i.
    pub to: [f64; 3],
    pub to_covariance: [[f64; 3]; 3],
    /// 0..1: with the pointer decoder the chain-averaged probability of the chosen partner
    /// (SPEC section 7); baselines that pair deterministically give 1.
    pub confidence: f64,
    /// 0..1: the share of chains that chose this partner themselves (the regress decoder:
    /// that land within 10 cm of the chains' mean); 1 for the baselines.
    #[serde(default = "one")]
    pub agreement: f64,
    /// The motion carrying the component's points onto its partner's, when they aligned: the
    /// picked object's box is moved by it (else SPEC's rule places it at `to`).
    #[serde(default)]
    pub align: Option<Alignment>,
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
    /// How a picked object is placed.
    pub placement: Placement,
    /// Which of a prediction's scores `min_confidence` applies to (and moves are ordered by).
    #[serde(default)]
    pub confidence: Confidence,
}

fn one() -> f64 {
    1.0
}

/// The score that decides whether to act on a prediction.
#[derive(Clone, Copy, Debug, Default, PartialEq, Eq, Serialize, Deserialize, clap::ValueEnum)]
#[serde(rename_all = "lowercase")]
pub enum Confidence {
    /// The chain-averaged probability of the chosen partner (SPEC section 7).
    #[default]
    Probability,
    /// The share of chains that chose that partner.
    Agreement,
}

impl Prediction {
    /// The prediction's score under `c`.
    pub fn score(&self, c: Confidence) -> f64 {
        match c {
            Confidence::Probability => self.confidence,
            Confidence::Agreement => self.agreement,
        }
    }
}

impl PlanParams {
    /// Checks the thresholds: finite, not negative, a confidence at most 1.
    pub fn validate(&self) -> crate::error::Result<()> {
        let ok = |v: f64| v.is_finite() && v >= 0.0;
        if !(ok(self.move_threshold) && ok(self.pick_radius) && ok(self.min_confidence))
            || self.min_confidence > 1.0
        {
            return Err(crate::error::Error::InvalidConfig(format!(
                "move threshold {}, pick radius {} (finite, not negative), min confidence {} (0 to 1)",
                self.move_threshold, self.pick_radius, self.min_confidence
            )));
        }
        Ok(())
    }
}

/// How a picked object is placed.
#[derive(Clone, Copy, Debug, PartialEq, Eq, Serialize, Deserialize, clap::ValueEnum)]
#[serde(rename_all = "lowercase")]
pub enum Placement {
    /// SPEC's rule: the box centre at the partner's mean, the yaw from its covariance.
    Mean,
    /// The box moved by the prediction's alignment of the two components' points, SPEC's rule
    /// where they did not align.
    Aligned,
}

/// Chosen on 200 validation episodes (README, "Results"): of move thresholds 0.05 / 0.1 / 0.2 m
/// and confidences 0.1 / 0.3 / 0.5, the smallest of each gave the shipped model the highest
/// Success and Fixed Strict; acting on the probability beat acting on the chains' agreement by
/// 4.5 points at 1 to 64 chains ("Results v2").
impl Default for PlanParams {
    fn default() -> Self {
        Self {
            move_threshold: 0.05,
            min_confidence: 0.1,
            pick_radius: 0.3,
            placement: Placement::Aligned,
            confidence: Confidence::Probability,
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

/// An openness action and what execution made of it: the openable acted on (index into the
/// episode's objects), `None` when no openable part was within `OPENABLE_RADIUS`.
#[derive(Clone, Debug, PartialEq, Serialize)]
pub struct Opened {
    pub at: [f64; 3],
    pub openness: f64,
    pub object: Option<usize>,
}

/// An executed plan: every object's end pose (openables with their openness) and the actions
/// as executed.
#[derive(Clone, Debug, PartialEq)]
pub struct Execution {
    pub end: Vec<Pose>,
    pub moves: Vec<Move>,
    pub opened: Vec<Opened>,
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
            d > p.move_threshold && q.score(p.confidence) >= p.min_confidence
        })
        .copied()
        .collect();
    moves.sort_by(|a, b| b.score(p.confidence).total_cmp(&a.score(p.confidence)));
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

/// Executes a plan on the episode's shuffled state: each openness action sets the openable
/// whose part passes nearest its point (anywhere on its sweep, within `OPENABLE_RADIUS`) to
/// its openness, carrying a drawer's contents along; then the `moves` (already in order).
pub fn execute(
    e: &Episode,
    moves: &[Prediction],
    openness_actions: &[OpennessAction],
    p: &PlanParams,
) -> Execution {
    let room = &e.room;
    let mut poses: Vec<OrientedBox> = e.objects.iter().map(|o| o.start.oriented_box()).collect();
    let mut openness = e.openness(Stage::Unshuffle);
    let openable_object: Vec<usize> = (0..e.objects.len())
        .filter(|&k| e.objects[k].openable.is_some())
        .collect();
    let mut opened = Vec::with_capacity(openness_actions.len());
    for a in openness_actions {
        let target = room.openable_at(a.at);
        if let Some(j) = target {
            let op = &room.openables[j];
            let new = a.openness.clamp(0.0, 1.0);
            if let Motion::Slide { direction, travel } = op.motion {
                // What rests in the drawer moves with it.
                let tray = op.outline_at(openness[j]);
                let (lo, hi) = tray.y_range();
                let shift = (new - openness[j]) * travel;
                let inside = |b: &OrientedBox| {
                    let bottom = b.y_range().0;
                    let over = [b.center[0], tray.center[1], b.center[2]];
                    bottom >= lo - 1e-6 && bottom < hi && tray.distance(over) == 0.0
                };
                for k in e.pickupables() {
                    if inside(&poses[k]) {
                        for (c, d) in poses[k].center.iter_mut().zip(direction) {
                            *c += shift * d;
                        }
                    }
                }
            }
            openness[j] = new;
            poses[openable_object[j]] = op.outline_at(new);
        }
        opened.push(Opened {
            at: a.at,
            openness: a.openness,
            object: target.map(|j| openable_object[j]),
        });
    }
    let solids = room.solids_at(&openness);
    let surfaces: Vec<Surface> = (0..room.surfaces.len())
        .filter_map(|i| room.surface_at(i, &openness))
        .collect();
    let pickupable: Vec<bool> = e.objects.iter().map(|o| o.pickupable).collect();
    let mut moved = vec![false; poses.len()];
    let mut done = Vec::with_capacity(moves.len());
    for m in moves {
        let dist = |b: &OrientedBox| {
            (0..3)
                .map(|a| (b.center[a] - m.from[a]).powi(2))
                .sum::<f64>()
                .sqrt()
        };
        let pick = (0..poses.len())
            .filter(|&k| pickupable[k] && !moved[k] && dist(&poses[k]) <= p.pick_radius)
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
            // Where the box's centre goes and its yaw: carried by the alignment, else at mu~
            // with SPEC's yaw rule.
            let align = m.align.filter(|_| p.placement == Placement::Aligned);
            let (to, yaw) = match &align {
                // The alignment carries the shuffled stage's pose (before any openness
                // action moved a drawer's contents) to the goal's.
                Some(a) => {
                    let b = a.apply_box(&e.objects[k].start.oriented_box());
                    (b.center, b.yaw)
                }
                None => (m.to, placement_yaw(&m.to_covariance, cur.size, cur.yaw)),
            };
            record.yaw = Some(yaw);
            let h = cur.size[1];
            // The highest surface under the centre whose top is not above the box's bottom +
            // 5 cm; the floor when none is.
            let limit = to[1] - 0.5 * h + 0.05;
            let surface = surfaces
                .iter()
                .filter(|s| s.y() <= limit && s.clearance >= h && contains_point(s, to[0], to[2]))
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
                        .any(|(j, o)| j != k && pickupable[j] && o.intersects(b, 1e-6))
            };
            // Nudged to the nearest free spot: rings of 2 cm out to 30 cm, 16 directions each.
            let spot = (0..=15).find_map(|ring| {
                let r = ring as f64 * 0.02;
                let dirs = if ring == 0 { 1 } else { 16 };
                (0..dirs).find_map(|d| {
                    let a = d as f64 * std::f64::consts::TAU / 16.0;
                    let b = OrientedBox {
                        center: [to[0] + r * a.cos(), base + 0.5 * h, to[2] + r * a.sin()],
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
    let end = e
        .objects
        .iter()
        .zip(&poses)
        .map(|(o, b)| match o.openable {
            Some(j) => Pose::openable(b, openness[j]),
            None => Pose::from(b),
        })
        .collect();
    Execution {
        end,
        moves: done,
        opened,
    }
}

#[cfg(test)]
mod tests {
    use super::*;
    use crate::eval::metrics::score;
    use crate::sim::episode::{Intrinsics, Split};

    #[test]
    fn the_chosen_confidence_decides_and_orders_the_moves() {
        let at = |x: f64, confidence: f64, agreement: f64| Prediction {
            from: [0.0; 3],
            to: [x, 0.0, 0.0],
            to_covariance: [[0.01, 0.0, 0.0], [0.0, 0.01, 0.0], [0.0, 0.0, 0.01]],
            confidence,
            agreement,
            align: None,
        };
        // Far enough, each strong on one score and weak on the other; one too short to move.
        let preds = [at(1.0, 0.9, 0.2), at(2.0, 0.3, 0.8), at(0.01, 1.0, 1.0)];
        let by = |confidence| {
            let p = PlanParams {
                min_confidence: 0.5,
                confidence,
                ..PlanParams::default()
            };
            plan(&preds, &p).iter().map(|q| q.to[0]).collect::<Vec<_>>()
        };
        assert_eq!(by(Confidence::Probability), [1.0]);
        assert_eq!(by(Confidence::Agreement), [2.0]);
        let all = PlanParams {
            min_confidence: 0.0,
            confidence: Confidence::Agreement,
            ..PlanParams::default()
        };
        let order: Vec<f64> = plan(&preds, &all).iter().map(|q| q.to[0]).collect();
        assert_eq!(order, [2.0, 1.0]);
    }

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
    fn aligned_moves_carry_the_box_to_its_goal_pose() {
        let e = Episode::generate(Split::Val, 3, 2, false, Intrinsics::with_fov(64, 64, 90.0));
        let preds: Vec<Prediction> = e
            .moved
            .iter()
            .map(|&k| {
                let (s, g) = (&e.objects[k].start, &e.objects[k].goal);
                let yaw = g.yaw - s.yaw;
                let turned = OrientedBox {
                    center: [0.0; 3],
                    yaw,
                    size: [0.0; 3],
                }
                .rotate(s.center);
                Prediction {
                    from: s.center,
                    to: g.center,
                    to_covariance: [[1e-3, 0.0, 0.0], [0.0, 1e-3, 0.0], [0.0, 0.0, 1e-3]],
                    confidence: 1.0,
                    agreement: 1.0,
                    align: Some(Alignment {
                        yaw,
                        shift: std::array::from_fn(|a| g.center[a] - turned[a]),
                        residual: 0.0,
                    }),
                }
            })
            .collect();
        let p = PlanParams::default();
        let Execution { end, .. } = execute(&e, &plan(&preds, &p), &[], &p);
        for &k in &e.moved {
            let goal = &e.objects[k].goal;
            let iou =
                crate::sim::geometry::iou_box_3d(&goal.oriented_box(), &end[k].oriented_box());
            assert!(
                iou > 0.9,
                "{} ends at IoU {iou} with its goal",
                e.objects[k].name
            );
        }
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
                agreement: 1.0,
                align: None,
            })
            .collect();
        let p = PlanParams::default();
        let Execution { end, moves, .. } = execute(&e, &plan(&preds, &p), &[], &p);
        assert!(moves.iter().all(|m| m.object.is_some()), "{moves:?}");
        let goal: Vec<Pose> = e.objects.iter().map(|o| o.goal.clone()).collect();
        let start: Vec<Pose> = e.objects.iter().map(|o| o.start.clone()).collect();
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
        let x = execute(&e, &far, &[], &p);
        assert_eq!(x.end, start);
        assert_eq!(x.moves[0].object, None);
    }

    /// An openness action restores the openable the shuffle changed (found from a point of
    /// its goal-state part), after which the episode scores as if nothing of it changed; an
    /// action far from every openable does nothing; closing a drawer carries its contents.
    #[test]
    fn openness_actions_are_executed_and_scored() {
        use crate::sim::room::Motion;
        let intr = Intrinsics::with_fov(64, 64, 90.0);
        let e = (0..50)
            .map(|i| Episode::generate(Split::Val, 0, i, false, intr))
            .find(|e| !e.opened.is_empty() && !e.moved.is_empty())
            .expect("an episode with a move and an openness change");
        let k = e.opened[0];
        let goal: Vec<Pose> = e.objects.iter().map(|o| o.goal.clone()).collect();
        let start: Vec<Pose> = e.objects.iter().map(|o| o.start.clone()).collect();
        let p = PlanParams::default();
        let restore = OpennessAction {
            at: e.objects[k].goal.center,
            openness: e.objects[k].goal.openness.unwrap(),
        };
        let x = execute(&e, &[], &[restore], &p);
        assert_eq!(x.opened[0].object, Some(k));
        assert_eq!(x.end[k].openness, e.objects[k].goal.openness);
        assert!((x.end[k].center[0] - goal[k].center[0]).abs() < 1e-9);
        let left = score(&goal, &start, &start);
        let fixed = score(&goal, &start, &x.end);
        let n0 = (e.moved.len() + 1) as f64;
        assert_eq!(left.misplaced, Some(1.0));
        assert!(
            (fixed.misplaced.unwrap() - (n0 - 1.0) / n0).abs() < 1e-12,
            "{fixed:?}"
        );
        assert!((fixed.fixed_strict - 1.0 / n0).abs() < 1e-12);
        // Nothing near: nothing happens.
        let far = OpennessAction {
            at: [-5.0, 0.0, -5.0],
            openness: 1.0,
        };
        let x = execute(&e, &[], &[far], &p);
        assert_eq!((x.opened[0].object, &x.end), (None, &start));
        // A drawer holding an object, closed: the object rides in with it.
        let (e, j, obj) = (0..20)
            .flat_map(|layout| (0..3).map(move |i| (layout, i)))
            .map(|(layout, i)| Episode::generate(Split::Train, layout, i, false, intr))
            .find_map(|e| {
                let room = e.goal_room();
                room.objects
                    .iter()
                    .enumerate()
                    .find_map(|(k, o)| {
                        let j = room.surfaces[o.surface].openable?;
                        matches!(room.openables[j].motion, Motion::Slide { .. })
                            .then_some(j)
                            .map(|j| (k, j))
                    })
                    .filter(|(k, _)| !e.moved.contains(k))
                    .map(|(k, j)| (e.clone(), j, k))
            })
            .expect("an object resting in an open drawer");
        let room = e.goal_room();
        let Motion::Slide { direction, travel } = room.openables[j].motion else {
            unreachable!()
        };
        let before = e.objects[obj].start.center;
        let opened_to = room.openables[j].openness;
        let close = OpennessAction {
            at: room.openables[j].outline_at(opened_to).center,
            openness: 0.0,
        };
        let x = execute(&e, &[], &[close], &p);
        let d = e.pickupables().count() + j;
        assert_eq!(x.opened[0].object, Some(d));
        for a in 0..3 {
            let want = before[a] - opened_to * travel * direction[a];
            assert!(
                (x.end[obj].center[a] - want).abs() < 1e-9,
                "{a}: {} vs {want}",
                x.end[obj].center[a]
            );
        }
        // Closed away, it now counts as misplaced, and so does the drawer.
        let m = score(&goal_of(&e), &start_of(&e), &x.end);
        assert!(m.success == 0.0);
    }

    fn goal_of(e: &Episode) -> Vec<Pose> {
        e.objects.iter().map(|o| o.goal.clone()).collect()
    }

    fn start_of(e: &Episode) -> Vec<Pose> {
        e.objects.iter().map(|o| o.start.clone()).collect()
    }
}
