//! Openness changes from the observations: which changed components are an opened or closed
//! drawer, door, fridge or microwave (not moved objects), and the "set openness" actions of the
//! plan (SPEC section 9's `openness`).
//!
//! What this asks of the world is what RoomR's `open` action asks of AI2-THOR: the openable
//! parts near a place and how they move (a drawer slides, a door swings about its hinge), never
//! their openness in either stage or which of them changed. A component is an openable's when
//! most of its points lie on that openable's parts at some openness and the other stage saw
//! through most of them (a part that moved leaves free space behind; an object lying on a part
//! that did not move is a colour change at the same depth), and when it spans a good share of
//! the part (an object standing in a drawer lies in what the drawer's boards sweep). Each stage's openness of such an
//! openable is the one whose parts hold the most of that stage's points; the action sets the
//! goal side's, or closes a part seen only open on the shuffled side.

use crate::scene::openable::{Openable, OPENABLE_RADIUS};
pub use crate::tokens::OpennessAction;

/// One side's changed points in components, as recognition needs them.
pub struct SidePoints<'a> {
    pub xyz: &'a [[f32; 3]],
    /// Per point: the other stage saw through it.
    pub seen_through: &'a [bool],
    /// Per point: its component (`None`: noise).
    pub label: &'a [Option<u32>],
    pub components: usize,
}

/// The recognised openness changes of an episode.
#[derive(Clone, Debug, Default, PartialEq)]
pub struct Recognised {
    pub actions: Vec<OpennessAction>,
    /// Per side and component: the openable (index into the room's openables) it is part of.
    pub openable: [Vec<Option<usize>>; 2],
}

/// Openness is estimated on this grid (steps of 0.05; RoomR scores within 0.2).
const GRID: usize = 20;
/// Share of a component's points that must lie on one openable's parts.
const ON_PARTS: f64 = 0.6;
/// Share of them the other stage must have seen through.
const SEEN_THROUGH: f64 = 0.5;
/// Points of a component tested (evenly strided).
const SAMPLE: usize = 256;
/// A component's bounding box must span this share of the part's outline (its diagonals): an
/// object standing in a drawer lies in what the drawer's boards sweep, but is far smaller.
const EXTENT: f64 = 0.4;
/// Below this difference of the two stages' estimates the openable did not change.
const UNCHANGED: f64 = 0.2;

fn diagonal(points: &[[f64; 3]]) -> f64 {
    (0..3)
        .map(|a| {
            let (lo, hi) = points
                .iter()
                .fold((f64::INFINITY, f64::NEG_INFINITY), |(l, h), p| {
                    (l.min(p[a]), h.max(p[a]))
                });
            (hi - lo).powi(2)
        })
        .sum::<f64>()
        .sqrt()
}

fn openness_of(step: usize) -> f64 {
    step as f64 / GRID as f64
}

/// How many of `points` lie within `tolerance` of `op`'s parts at openness `o`.
fn on_parts(op: &Openable, o: f64, points: &[[f64; 3]], tolerance: f64) -> usize {
    let parts: Vec<_> = op.parts_at(o).collect();
    points
        .iter()
        .filter(|p| parts.iter().any(|b| b.distance(**p) <= tolerance))
        .count()
}

/// The openness on the grid whose parts hold the most of `points` (the lowest on ties), with
/// that count.
fn best_openness(op: &Openable, points: &[[f64; 3]], tolerance: f64) -> (f64, usize) {
    (0..=GRID)
        .map(|s| {
            (
                openness_of(s),
                on_parts(op, openness_of(s), points, tolerance),
            )
        })
        .fold((0.0, 0), |best, c| if c.1 > best.1 { c } else { best })
}

/// Every `len / SAMPLE`-th index (all when fewer).
fn strided(indices: &[usize]) -> impl Iterator<Item = usize> + '_ {
    let step = indices.len().div_ceil(SAMPLE).max(1);
    indices.iter().step_by(step).copied()
}

/// Recognises the openness changes among both sides' components. `tolerance` (metres) is how
/// far from a part's surface its observed points may lie (depth noise included).
pub fn recognise(openables: &[Openable], sides: [&SidePoints; 2], tolerance: f64) -> Recognised {
    let mut openable: [Vec<Option<usize>>; 2] = [0, 1].map(|s| vec![None; sides[s].components]);
    // Per side and openable: the sampled points of its components.
    let mut held: [Vec<Vec<[f64; 3]>>; 2] = [0, 1].map(|_| vec![Vec::new(); openables.len()]);
    for (s, side) in sides.iter().enumerate() {
        let mut members: Vec<Vec<usize>> = vec![Vec::new(); side.components];
        for (i, l) in side.label.iter().enumerate() {
            if let Some(l) = l {
                members[*l as usize].push(i);
            }
        }
        for (c, m) in members.iter().enumerate() {
            let through = m.iter().filter(|&&i| side.seen_through[i]).count();
            if m.is_empty() || (through as f64) < SEEN_THROUGH * m.len() as f64 {
                continue;
            }
            let points: Vec<[f64; 3]> = strided(m).map(|i| side.xyz[i].map(f64::from)).collect();
            let centre: [f64; 3] = std::array::from_fn(|a| {
                points.iter().map(|p| p[a]).sum::<f64>() / points.len() as f64
            });
            let extent = diagonal(&points);
            let best = openables
                .iter()
                .enumerate()
                .filter(|(_, op)| {
                    let size = op.outline.size;
                    let outline =
                        (size[0] * size[0] + size[1] * size[1] + size[2] * size[2]).sqrt();
                    extent >= EXTENT * outline && op.sweep_distance(centre) <= OPENABLE_RADIUS
                })
                .map(|(j, op)| (j, best_openness(op, &points, tolerance).1))
                .max_by_key(|&(j, n)| (n, std::cmp::Reverse(j)));
            if let Some((j, n)) = best {
                if n as f64 >= ON_PARTS * points.len() as f64 {
                    openable[s][c] = Some(j);
                    held[s][j].extend(points);
                }
            }
        }
    }
    let mut actions = Vec::new();
    for (j, op) in openables.iter().enumerate() {
        let [goal, now] = [0, 1]
            .map(|s| (!held[s][j].is_empty()).then(|| best_openness(op, &held[s][j], tolerance).0));
        let target = match (goal, now) {
            (None, None) => continue,
            (Some(g), Some(u)) if (g - u).abs() < UNCHANGED => continue,
            (Some(g), _) => g,
            // Seen only on the shuffled side: a part now open was closed at the goal (the
            // goal's closed part hid nothing the shuffled stage saw through); a part now
            // closed was open, how far unseen: the middle of the shuffle's range.
            (None, Some(u)) if u >= UNCHANGED => 0.0,
            (None, Some(_)) => 0.75,
        };
        // The place: the part's outline centre where it was seen (the goal side's estimate,
        // else the shuffled side's), which the executor's nearest-part rule takes back to
        // this openable (a points' mean may lie off every sampled outline).
        let seen_at = goal.or(now).expect("seen on a side");
        actions.push(OpennessAction {
            at: op.outline_at(seen_at).center,
            openness: target,
        });
    }
    Recognised { actions, openable }
}

#[cfg(test)]
mod tests {
    use super::*;
    use crate::scene::geometry::OrientedBox;
    use crate::scene::openable::Motion;

    /// Points on the surfaces of `op`'s parts at openness `o`: a grid over each part's faces.
    fn part_points(op: &Openable, o: f64) -> Vec<[f32; 3]> {
        let mut out = Vec::new();
        for b in op.parts_at(o) {
            for c in b.corners() {
                out.push(c.map(|v| v as f32));
            }
            let n = 6;
            for u in 0..=n {
                for v in 0..=n {
                    let (u, v) = (u as f64 / n as f64 - 0.5, v as f64 / n as f64 - 0.5);
                    for local in [
                        [u, v, 0.5],
                        [u, v, -0.5],
                        [0.5, u, v],
                        [-0.5, u, v],
                        [u, 0.5, v],
                    ] {
                        let r = b.rotate(std::array::from_fn(|a| local[a] * b.size[a]));
                        out.push(std::array::from_fn(|a| (b.center[a] + r[a]) as f32));
                    }
                }
            }
        }
        out
    }

    /// A drawer (a tray with its front, sliding out 40 cm along +z) and a cabinet door
    /// (hinged on its left edge, swinging 90 degrees), a metre apart, as a room's are built.
    fn openables() -> Vec<Openable> {
        let at = |center: [f64; 3], size: [f64; 3]| OrientedBox {
            center,
            yaw: 0.0,
            size,
        };
        let drawer = Openable {
            category: "drawer".into(),
            motion: Motion::Slide {
                direction: [0.0, 0.0, 1.0],
                travel: 0.4,
            },
            parts: vec![
                at([1.0, 0.7, 1.24], [0.5, 0.16, 0.02]),
                at([1.0, 0.63, 1.0], [0.46, 0.01, 0.46]),
                at([0.78, 0.67, 1.0], [0.01, 0.08, 0.46]),
                at([1.22, 0.67, 1.0], [0.01, 0.08, 0.46]),
            ],
            outline: at([1.0, 0.7, 1.01], [0.5, 0.16, 0.48]),
        };
        let panel = at([2.5, 0.45, 1.24], [0.5, 0.7, 0.02]);
        let door = Openable {
            category: "cabinet".into(),
            motion: Motion::Swing {
                hinge: [2.25, 0.0, 1.25],
                swing: -90.0,
            },
            parts: vec![panel],
            outline: panel,
        };
        vec![drawer, door]
    }

    fn side<'a>(
        xyz: &'a [[f32; 3]],
        through: &'a [bool],
        label: &'a [Option<u32>],
    ) -> SidePoints<'a> {
        SidePoints {
            xyz,
            seen_through: through,
            label,
            components: label.iter().flatten().max().map_or(0, |&l| l as usize + 1),
        }
    }

    #[test]
    fn opened_parts_become_actions_to_their_goal_openness() {
        let ops = openables();
        for (j, op) in ops.iter().enumerate() {
            for (goal, now) in [(0.0, 0.8), (0.6, 0.0), (1.0, 0.0)] {
                let pts = [part_points(op, goal), part_points(op, now)];
                let through = pts.each_ref().map(|p| vec![true; p.len()]);
                let label = pts.each_ref().map(|p| vec![Some(0); p.len()]);
                let sides = [0, 1].map(|s| side(&pts[s], &through[s], &label[s]));
                let r = recognise(&ops, [&sides[0], &sides[1]], 0.01);
                assert_eq!(
                    r.openable,
                    [vec![Some(j)], vec![Some(j)]],
                    "{} {goal} {now}",
                    op.category
                );
                assert_eq!(r.actions.len(), 1);
                assert!((r.actions[0].openness - goal).abs() <= 0.1, "{r:?}");
                // Seen on the shuffled side alone (the goal's closed part was hidden).
                if goal == 0.0 {
                    let none = side(&[], &[], &[]);
                    let r = recognise(&ops, [&none, &sides[1]], 0.01);
                    assert_eq!(r.actions.len(), 1);
                    assert_eq!(r.actions[0].openness, 0.0);
                }
            }
        }
    }

    #[test]
    fn colour_changes_on_a_part_and_unchanged_parts_are_not_openness_changes() {
        let ops = openables();
        let op = &ops[0];
        let pts = part_points(op, 0.5);
        let label = vec![Some(0); pts.len()];
        // An object lying on a part: the other stage saw the part at the same depth.
        let colour_only = vec![false; pts.len()];
        let s = side(&pts, &colour_only, &label);
        let r = recognise(&ops, [&s, &s], 0.01);
        assert_eq!(
            r,
            Recognised {
                actions: vec![],
                openable: [vec![None], vec![None]]
            }
        );
        // The same openness on both sides: recognised as the part, but no action.
        let through = vec![true; pts.len()];
        let s = side(&pts, &through, &label);
        let r = recognise(&ops, [&s, &s], 0.01);
        assert!(r.actions.is_empty());
        // Points away from every part.
        let far: Vec<[f32; 3]> = pts.iter().map(|p| [p[0], p[1] + 5.0, p[2]]).collect();
        let s = side(&far, &through, &label);
        let r = recognise(&ops, [&s, &s], 0.01);
        assert_eq!(r.openable, [vec![None], vec![None]]);
    }
}
