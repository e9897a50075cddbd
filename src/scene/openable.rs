//! Openable parts (RoomR's Drawer, Cabinet, Fridge, Microwave) as geometry and kinematics:
//! their moving parts when closed and how those parts follow the openness. This is what an
//! openness change is recognised against (`perception::openness`) and what RoomR's `open`
//! action finds at a place; the simulator's openables add the receptacle they belong to and
//! their colour (`sim::room::Openable`), a recording's come from a JSON list
//! (`plan::recorded::read_openables`).

use super::geometry::{turn, OrientedBox};
use serde::{Deserialize, Serialize};

/// How an openable's moving parts follow its openness.
#[derive(Clone, Copy, Debug, PartialEq, Serialize, Deserialize)]
#[serde(rename_all = "snake_case")]
pub enum Motion {
    /// A drawer: slides along `direction` (unit, world) by openness x `travel` metres.
    Slide { direction: [f64; 3], travel: f64 },
    /// A door: swings about the vertical line through `hinge` by openness x `swing` degrees
    /// of yaw (+-90).
    Swing { hinge: [f64; 3], swing: f64 },
}

/// An openable part: what it is, how it moves, and its moving parts when closed.
#[derive(Clone, Debug, PartialEq, Serialize, Deserialize)]
pub struct Openable {
    /// "drawer", "cabinet", "fridge" or "microwave" (RoomR's object type, lower case).
    pub category: String,
    pub motion: Motion,
    /// The moving parts when closed: a drawer's tray, a door's panel.
    pub parts: Vec<OrientedBox>,
    /// The moving part's outline when closed (an episode's pose of the part follows the
    /// openness).
    pub outline: OrientedBox,
}

/// How far from an openness action's point an openable part may be (at any openness), metres.
pub const OPENABLE_RADIUS: f64 = 0.5;

/// The openable (index into `openables`) whose part passes nearest `at` anywhere on its sweep,
/// within `OPENABLE_RADIUS`: what RoomR's `open` finds in view at a place. It reads the
/// geometry alone, never which openable changed.
pub fn openable_at<'a>(
    openables: impl IntoIterator<Item = &'a Openable>,
    at: [f64; 3],
) -> Option<usize> {
    openables
        .into_iter()
        .map(|op| op.sweep_distance(at))
        .enumerate()
        .filter(|&(_, d)| d <= OPENABLE_RADIUS)
        .min_by(|x, y| x.1.total_cmp(&y.1))
        .map(|(j, _)| j)
}

impl Openable {
    /// Box `b` (closed) moved as the part moves at `openness`.
    pub fn moved(&self, b: &OrientedBox, openness: f64) -> OrientedBox {
        match self.motion {
            Motion::Slide { direction, travel } => {
                let t = openness * travel;
                OrientedBox {
                    center: std::array::from_fn(|a| b.center[a] + t * direction[a]),
                    ..*b
                }
            }
            Motion::Swing { hinge, swing } => {
                let r = turn(
                    openness * swing,
                    [b.center[0] - hinge[0], 0.0, b.center[2] - hinge[2]],
                );
                OrientedBox {
                    center: [hinge[0] + r[0], b.center[1], hinge[2] + r[2]],
                    yaw: b.yaw + openness * swing,
                    size: b.size,
                }
            }
        }
    }

    /// Checks the geometry: at least one part; every box finite, within 10 km of the origin,
    /// with sides of more than 0 and at most 50 m; a slide along a unit direction by 0 to 50 m,
    /// a swing of at most 180 degrees about a finite hinge.
    pub fn validate(&self) -> std::result::Result<(), String> {
        let check = |what: &str, b: &OrientedBox| {
            let ok = b.center.iter().all(|c| c.is_finite() && c.abs() <= 1e4)
                && b.yaw.is_finite()
                && b.size
                    .iter()
                    .all(|s| s.is_finite() && *s > 0.0 && *s <= 50.0);
            if ok {
                Ok(())
            } else {
                Err(format!(
                    "{what} {b:?}: centre within 10 km, sides of more than 0 to 50 m"
                ))
            }
        };
        if self.parts.is_empty() {
            return Err("no parts".into());
        }
        for (k, p) in self.parts.iter().enumerate() {
            check(&format!("parts[{k}]"), p)?;
        }
        check("outline", &self.outline)?;
        match self.motion {
            Motion::Slide { direction, travel } => {
                let norm = direction.iter().map(|d| d * d).sum::<f64>().sqrt();
                if !((norm - 1.0).abs() < 1e-3
                    && travel.is_finite()
                    && (0.0..=50.0).contains(&travel))
                {
                    return Err(format!(
                        "slide along {direction:?} by {travel} m: a unit direction, 0 to 50 m"
                    ));
                }
            }
            Motion::Swing { hinge, swing } => {
                if !(hinge.iter().all(|h| h.is_finite() && h.abs() <= 1e4)
                    && swing.is_finite()
                    && swing.abs() <= 180.0)
                {
                    return Err(format!(
                        "swing of {swing} degrees about {hinge:?}: at most 180, a finite hinge"
                    ));
                }
            }
        }
        Ok(())
    }

    /// The moving parts at `openness`.
    pub fn parts_at(&self, openness: f64) -> impl Iterator<Item = OrientedBox> + '_ {
        self.parts.iter().map(move |p| self.moved(p, openness))
    }

    /// The outline at `openness`.
    pub fn outline_at(&self, openness: f64) -> OrientedBox {
        self.moved(&self.outline, openness)
    }

    /// Distance from `p` to the outline anywhere on its sweep (sampled at 0, 1/4, ..., 1).
    pub fn sweep_distance(&self, p: [f64; 3]) -> f64 {
        [0.0, 0.25, 0.5, 0.75, 1.0]
            .iter()
            .map(|&o| self.outline_at(o).distance(p))
            .fold(f64::INFINITY, f64::min)
    }
}
