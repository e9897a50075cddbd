//! Procedural rooms (SPEC section 3): a rectangular floor, receptacles made of solid parts with
//! their support surfaces and openable parts (drawers, cabinet, fridge and microwave doors whose
//! openness moves real geometry), and 7-18 pickupable objects resting on those surfaces without
//! interpenetration (7-24 in a house). Everything is drawn from a seed.

use super::catalog::{ReceptacleKind, RoomType, Shape, FLAT};
use crate::rng::Draw;
use crate::scene::geometry::OrientedBox;
use crate::scene::openable::{openable_at, Motion, Openable as Part};
use serde::{Deserialize, Serialize};

/// Wall height, metres.
pub const WALL_HEIGHT: f64 = 2.6;
/// Gap kept between receptacles (walking room) and between an object and its surface's edge.
pub const RECEPTACLE_GAP: f64 = 0.3;

/// A horizontal rectangle objects can rest on.
#[derive(Clone, Debug, PartialEq, Serialize, Deserialize)]
pub struct Surface {
    /// Index of its receptacle in the room.
    pub receptacle: usize,
    /// The rectangle: centre at the surface height, size (width, 0, depth).
    pub rect: OrientedBox,
    /// Largest object height that fits above it.
    pub clearance: f64,
    /// The openable that encloses it: a drawer's bottom (it moves with the drawer) or the
    /// inside of a door's compartment. Such a surface holds objects only while its openable is
    /// open at least `OPEN_ENOUGH`.
    #[serde(default, skip_serializing_if = "Option::is_none")]
    pub openable: Option<usize>,
}

impl Surface {
    pub fn y(&self) -> f64 {
        self.rect.center[1]
    }

    pub fn area(&self) -> f64 {
        self.rect.size[0] * self.rect.size[2]
    }

    /// Whether `b`'s footprint lies inside the rectangle, `margin` from its edges.
    pub fn holds(&self, b: &OrientedBox, margin: f64) -> bool {
        b.footprint().iter().all(|p| {
            let [lx, _, lz] = self.rect.local([p[0], self.rect.center[1], p[1]]);
            lx.abs() <= 0.5 * self.rect.size[0] - margin
                && lz.abs() <= 0.5 * self.rect.size[2] - margin
        })
    }
}

/// A piece of furniture: its solid parts (what the renderer draws and objects must not enter)
/// and its surfaces.
#[derive(Clone, Debug, PartialEq, Serialize, Deserialize)]
pub struct Receptacle {
    pub kind: ReceptacleKind,
    /// The room of the house it stands in.
    #[serde(default)]
    pub region: usize,
    /// The bounding box of the whole piece.
    pub bounds: OrientedBox,
    pub parts: Vec<OrientedBox>,
    pub colour: [f32; 3],
    /// How far in front (local +z) its openables reach when fully open, metres.
    #[serde(default)]
    pub reach: f64,
}

impl Receptacle {
    /// The bounds grown forward by the reach: what no other piece, and no camera, may enter.
    pub fn swept(&self) -> OrientedBox {
        let shift = self.bounds.rotate([0.0, 0.0, 0.5 * self.reach]);
        OrientedBox {
            center: [
                self.bounds.center[0] + shift[0],
                self.bounds.center[1],
                self.bounds.center[2] + shift[2],
            ],
            size: [
                self.bounds.size[0],
                self.bounds.size[1],
                self.bounds.size[2] + self.reach,
            ],
            ..self.bounds
        }
    }
}

/// An openable part of a receptacle: its geometry and kinematics (`scene::openable`), the
/// receptacle it belongs to, its colour and its goal openness. episode.json writes the
/// part's fields beside the receptacle's index and the colour, as one object.
#[derive(Clone, Debug, PartialEq, Serialize, Deserialize)]
pub struct Openable {
    pub receptacle: usize,
    #[serde(flatten)]
    pub part: Part,
    pub colour: [f32; 3],
    /// Openness in the goal state; in episode.json it is the episode object's goal openness.
    #[serde(skip)]
    pub openness: f64,
}

/// Openness from which an enclosed surface can take objects (and an openness change flips a
/// part between closed, 0, and at least this open).
pub const OPEN_ENOUGH: f64 = 0.5;

/// A pickupable object of the room in its goal pose.
#[derive(Clone, Debug, PartialEq, Serialize, Deserialize)]
pub struct RoomObject {
    pub name: String,
    pub category: String,
    pub shape: Shape,
    pub colour: [f32; 3],
    pub pose: OrientedBox,
    /// Index of the surface it rests on.
    pub surface: usize,
}

/// One room of a house: its type and floor rectangle (x, z) between the wall faces.
#[derive(Clone, Copy, Debug, PartialEq, Serialize, Deserialize)]
pub struct Region {
    pub kind: RoomType,
    pub lo: [f64; 2],
    pub hi: [f64; 2],
}

impl Region {
    pub fn contains(&self, p: [f64; 2], margin: f64) -> bool {
        p[0] >= self.lo[0] + margin
            && p[0] <= self.hi[0] - margin
            && p[1] >= self.lo[1] + margin
            && p[1] <= self.hi[1] - margin
    }
}

/// A single room, or a house of 2-4 rooms (`regions`) separated by interior walls with doors.
#[derive(Clone, Debug, PartialEq, Serialize, Deserialize)]
pub struct Room {
    /// The type of a single room; a house's first room.
    pub kind: RoomType,
    /// Floor extent along x and z; the floor spans [0, size[0]] x [0, size[1]].
    pub size: [f64; 2],
    /// The rooms of the floor: one for a single room.
    pub regions: Vec<Region>,
    /// Interior wall segments (a house's; none in a single room), floor to ceiling except
    /// the lintels above doors.
    #[serde(default)]
    pub walls: Vec<OrientedBox>,
    pub receptacles: Vec<Receptacle>,
    pub surfaces: Vec<Surface>,
    /// Drawers and doors (none in version 1 episodes).
    #[serde(default)]
    pub openables: Vec<Openable>,
    /// The objects in their goal poses (in `episode.json` they are the episode's `objects`).
    #[serde(skip)]
    pub objects: Vec<RoomObject>,
}

impl Room {
    /// The openable (index into `self.openables`) RoomR's `open` finds at `at`
    /// (`scene::openable::openable_at`).
    pub fn openable_at(&self, at: [f64; 3]) -> Option<usize> {
        openable_at(self.openables.iter().map(|o| &o.part), at)
    }

    /// The goal-state openness of every openable.
    pub fn goal_openness(&self) -> Vec<f64> {
        self.openables.iter().map(|o| o.openness).collect()
    }

    /// Surface `i` as it is when the openables have `openness`: `None` while its openable is
    /// less open than `OPEN_ENOUGH`; a drawer's bottom moved out with the drawer and cut to the
    /// part outside the receptacle's front (what the agent can reach and see).
    pub fn surface_at(&self, i: usize, openness: &[f64]) -> Option<Surface> {
        let s = &self.surfaces[i];
        let Some(j) = s.openable else {
            return Some(s.clone());
        };
        let o = openness.get(j).copied().unwrap_or(0.0);
        if o < OPEN_ENOUGH {
            return None;
        }
        let op = &self.openables[j];
        let Motion::Slide { direction, .. } = op.part.motion else {
            return Some(s.clone());
        };
        let body = &self.receptacles[op.receptacle].bounds;
        let front = body.rotate([0.0, 0.0, 0.5 * body.size[2]]);
        let moved = op.part.moved(&s.rect, o);
        // Along the slide: where the rect's centre is past the front plane.
        let past: f64 = (0..3)
            .map(|a| (moved.center[a] - body.center[a] - front[a]) * direction[a])
            .sum();
        let half = 0.5 * s.rect.size[2];
        let (lo, hi) = ((past - half).max(0.0), past + half);
        if hi - lo < 0.05 {
            return None;
        }
        let shift = 0.5 * (lo + hi) - past;
        let mut rect = moved;
        for a in [0, 2] {
            rect.center[a] += shift * direction[a];
        }
        rect.size[2] = hi - lo;
        Some(Surface { rect, ..s.clone() })
    }

    /// Whether an object of `size` resting on `s` stays in the agent's view (the camera looks
    /// 30 degrees down from 1.58 m): nothing on a door compartment's floor under 30 cm (deep
    /// in the dark under a counter); nothing flat behind a door, under a shelf board, below
    /// 30 cm or above 1 m (all seen edge-on or hidden by a tray's walls); nothing under 8 cm
    /// tall above 1.3 m. Goal placements and shuffle targets keep to these, so that at least
    /// 97% of a room split's moved objects are seen in both stages (99.6-99.8% measured).
    pub fn in_view(&self, s: &Surface, size: [f64; 3]) -> bool {
        let behind_door = s
            .openable
            .is_some_and(|j| matches!(self.openables[j].part.motion, Motion::Swing { .. }));
        let in_drawer = s.openable.is_some() && !behind_door;
        let y = s.y();
        let flat = is_flat(size);
        let under_board = s.clearance < 0.5 && !in_drawer;
        !(behind_door && (y < 0.3 || flat))
            && !(flat && (!(0.3..=1.0).contains(&y) || under_board))
            && !(y > 1.3 && size[1] < 0.08)
    }

    /// The colour of what surface `i` is made of (a drawer's tray, else its receptacle).
    pub fn surface_colour(&self, i: usize) -> [f32; 3] {
        let s = &self.surfaces[i];
        match s.openable.map(|j| &self.openables[j]) {
            Some(o) if matches!(o.part.motion, Motion::Slide { .. }) => o.colour,
            _ => self.receptacles[s.receptacle].colour,
        }
    }

    /// Everything solid when the openables have `openness`: walls, furniture, moving parts.
    pub fn solids_at(&self, openness: &[f64]) -> Vec<OrientedBox> {
        let mut solids: Vec<OrientedBox> = self
            .receptacles
            .iter()
            .flat_map(|r| r.parts.iter().copied())
            .chain(self.walls.iter().copied())
            .collect();
        for (j, o) in self.openables.iter().enumerate() {
            solids.extend(o.part.parts_at(openness.get(j).copied().unwrap_or(0.0)));
        }
        solids
    }
}

/// Whether an object of `size` is flat (its smallest side under `catalog::FLAT`).
pub fn is_flat(size: [f64; 3]) -> bool {
    size.iter().copied().fold(f64::INFINITY, f64::min) < FLAT
}

/// A free pose of an object of `size` and `yaw` resting on surface `s` (as it is now), clear
/// of `obstacles`; `None` after 50 tries.
pub fn place_among(
    s: &Surface,
    size: [f64; 3],
    yaw: f64,
    draw: &mut Draw,
    obstacles: impl Iterator<Item = OrientedBox>,
) -> Option<OrientedBox> {
    if size[1] > s.clearance {
        return None;
    }
    let obstacles: Vec<OrientedBox> = obstacles.collect();
    for _ in 0..50 {
        let local = [
            draw.range(-0.5, 0.5) * s.rect.size[0],
            0.0,
            draw.range(-0.5, 0.5) * s.rect.size[2],
        ];
        let r = s.rect.rotate(local);
        let pose = OrientedBox {
            center: [
                s.rect.center[0] + r[0],
                s.y() + size[1] / 2.0,
                s.rect.center[2] + r[2],
            ],
            yaw,
            size,
        };
        if s.holds(&pose, 0.0) && !obstacles.iter().any(|o| o.intersects(&pose, 1e-6)) {
            return Some(pose);
        }
    }
    None
}
