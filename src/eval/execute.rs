//! A plan's execution in the simulator (SPEC section 8): openness actions first, each setting
//! the openable RoomR's `open` finds at its point, then the moves, each picking the nearest
//! object within the pick radius and placing it at the nearest free spot. What it makes of the
//! plan is what the metrics score.

use crate::plan::{placement_yaw, Placement, PlanParams, Prediction};
use crate::scene::frames::Stage;
use crate::scene::geometry::OrientedBox;
use crate::scene::openable::Motion;
use crate::sim::episode::{Episode, Pose};
use crate::sim::room::Surface;
use crate::tokens::OpennessAction;
use serde::{Deserialize, Serialize};

/// One move of a plan and what execution made of it.
#[derive(Clone, Debug, PartialEq, Serialize, Deserialize)]
pub struct Move {
    pub from: [f64; 3],
    pub to: [f64; 3],
    /// The yaw to place with (the current one unless Sigma~'s floor-plane part is elongated).
    pub yaw: Option<f64>,
    pub confidence: f64,
    /// The share of chains that chose this partner (1 for the baselines, and in dumps made
    /// before it was recorded).
    #[serde(default = "one")]
    pub agreement: f64,
    /// The object moved (index into the episode's objects), or `None` when nothing was within
    /// the pick radius, the object was already moved, or no free spot was found.
    pub object: Option<usize>,
    pub placed: Option<OrientedBox>,
}

/// An openness action and what execution made of it: the openable acted on (index into the
/// episode's objects), `None` when no openable part was within `OPENABLE_RADIUS`.
#[derive(Clone, Debug, PartialEq, Serialize, Deserialize)]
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

fn one() -> f64 {
    1.0
}

fn contains_point(s: &Surface, x: f64, z: f64) -> bool {
    let [lx, _, lz] = s.rect.local([x, s.rect.center[1], z]);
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
            if let Motion::Slide { direction, travel } = op.part.motion {
                // What rests in the drawer moves with it.
                let tray = op.part.outline_at(openness[j]);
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
            poses[openable_object[j]] = op.part.outline_at(new);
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
            agreement: m.agreement,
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
    use crate::plan::{align::Alignment, plan};
    use crate::scene::camera::Intrinsics;
    use crate::sim::episode::Split;

    #[test]
    fn aligned_moves_carry_the_box_to_its_goal_pose() {
        let e = Episode::generate(Split::Val, 3, 2, false, Intrinsics::with_fov(64, 64, 90.0));
        let preds: Vec<Prediction> = e
            .moved
            .iter()
            .map(|&k| {
                let (s, g) = (&e.objects[k].start, &e.objects[k].goal);
                let yaw = g.yaw - s.yaw;
                let turned = crate::scene::geometry::turn(yaw, s.center);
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
                crate::scene::geometry::iou_box_3d(&goal.oriented_box(), &end[k].oriented_box());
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
        let (goal, start) = (goal_of(&e), start_of(&e));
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
        use crate::scene::openable::Motion;
        let intr = Intrinsics::with_fov(64, 64, 90.0);
        let e = (0..50)
            .map(|i| Episode::generate(Split::Val, 0, i, false, intr))
            .find(|e| !e.opened.is_empty() && !e.moved.is_empty())
            .expect("an episode with a move and an openness change");
        let k = e.opened[0];
        let (goal, start) = (goal_of(&e), start_of(&e));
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
                        matches!(room.openables[j].part.motion, Motion::Slide { .. })
                            .then_some(j)
                            .map(|j| (k, j))
                    })
                    .filter(|(k, _)| !e.moved.contains(k))
                    .map(|(k, j)| (e.clone(), j, k))
            })
            .expect("an object resting in an open drawer");
        let room = e.goal_room();
        let Motion::Slide { direction, travel } = room.openables[j].part.motion else {
            unreachable!()
        };
        let before = e.objects[obj].start.center;
        let opened_to = room.openables[j].openness;
        let close = OpennessAction {
            at: room.openables[j].part.outline_at(opened_to).center,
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
