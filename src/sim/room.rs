//! Procedural rooms (SPEC section 3): a rectangular floor, receptacles made of solid parts with
//! their support surfaces and openable parts (drawers, cabinet, fridge and microwave doors whose
//! openness moves real geometry), and 7-18 pickupable objects resting on those surfaces without
//! interpenetration (7-24 in a house). Everything is drawn from a seed.

use super::catalog::{category, ReceptacleKind, RoomType, Shape, FLAT};
use super::explore::every_region_reachable;
use super::geometry::OrientedBox;
use super::Draw;
use serde::{Deserialize, Serialize};

/// Wall height, metres.
pub const WALL_HEIGHT: f64 = 2.6;
/// Gap kept between receptacles (walking room) and between an object and its surface's edge.
const RECEPTACLE_GAP: f64 = 0.3;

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
        let (s, c) = self.rect.yaw.to_radians().sin_cos();
        b.footprint().iter().all(|p| {
            let (dx, dz) = (p[0] - self.rect.center[0], p[1] - self.rect.center[2]);
            // Inverse yaw: local x = dx cos - dz sin, local z = dx sin + dz cos.
            let (lx, lz) = (dx * c - dz * s, dx * s + dz * c);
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

/// An openable part of a receptacle (RoomR's Drawer, Cabinet, Fridge, Microwave).
#[derive(Clone, Debug, PartialEq, Serialize, Deserialize)]
pub struct Openable {
    pub receptacle: usize,
    /// "drawer", "cabinet", "fridge" or "microwave": the episode object's category.
    pub category: String,
    pub motion: Motion,
    /// The moving parts when closed: a drawer's tray, a door's panel.
    pub parts: Vec<OrientedBox>,
    /// The moving part's outline when closed (its pose in episode.json follows the openness).
    pub outline: OrientedBox,
    pub colour: [f32; 3],
    /// Openness in the goal state; in episode.json it is the episode object's goal openness.
    #[serde(skip)]
    pub openness: f64,
}

/// Openness from which an enclosed surface can take objects (and an openness change flips a
/// part between closed, 0, and at least this open).
pub const OPEN_ENOUGH: f64 = 0.5;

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
                let turn = OrientedBox {
                    center: [0.0; 3],
                    yaw: openness * swing,
                    size: [0.0; 3],
                };
                let r = turn.rotate([b.center[0] - hinge[0], 0.0, b.center[2] - hinge[2]]);
                OrientedBox {
                    center: [hinge[0] + r[0], b.center[1], hinge[2] + r[2]],
                    yaw: b.yaw + openness * swing,
                    size: b.size,
                }
            }
        }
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

/// How far from an openness action's point an openable part may be (at any openness), metres.
pub const OPENABLE_RADIUS: f64 = 0.5;

impl Room {
    /// The openable (index into `self.openables`) whose part passes nearest `at` anywhere on its
    /// sweep, within `OPENABLE_RADIUS`: what RoomR's `open` finds in view at a place. It reads the
    /// room's geometry, never which openable changed.
    pub fn openable_at(&self, at: [f64; 3]) -> Option<usize> {
        (0..self.openables.len())
            .map(|j| (j, self.openables[j].sweep_distance(at)))
            .filter(|&(_, d)| d <= OPENABLE_RADIUS)
            .min_by(|x, y| x.1.total_cmp(&y.1))
            .map(|(j, _)| j)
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
        let Motion::Slide { direction, .. } = op.motion else {
            return Some(s.clone());
        };
        let body = &self.receptacles[op.receptacle].bounds;
        let front = body.rotate([0.0, 0.0, 0.5 * body.size[2]]);
        let moved = op.moved(&s.rect, o);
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
            .is_some_and(|j| matches!(self.openables[j].motion, Motion::Swing { .. }));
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
            Some(o) if matches!(o.motion, Motion::Slide { .. }) => o.colour,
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
            solids.extend(o.parts_at(openness.get(j).copied().unwrap_or(0.0)));
        }
        solids
    }
}

/// Whether an object of `size` is flat (its smallest side under `catalog::FLAT`).
pub fn is_flat(size: [f64; 3]) -> bool {
    size.iter().copied().fold(f64::INFINITY, f64::min) < FLAT
}

fn within(b: &OrientedBox, region: &Region) -> bool {
    b.footprint().iter().all(|&p| region.contains(p, 0.0))
}

/// What a receptacle is made of: solid parts, surfaces, openables (their indices in the room
/// start at `first_openable`), and how far its openables reach forward.
struct Built {
    parts: Vec<OrientedBox>,
    surfaces: Vec<Surface>,
    openables: Vec<Openable>,
    reach: f64,
}

/// Board thickness of cases, the gap around a drawer or door, a tray's wall thickness, and a
/// drawer front's or door's thickness (metres).
const BOARD: f64 = 0.02;
const GAP: f64 = 0.004;
const TRAY: f64 = 0.01;
const FRONT: f64 = 0.02;

/// What fills one compartment of a case's front.
#[derive(Clone, Copy, PartialEq)]
enum Front {
    Drawer,
    /// A door, with interior shelves at these fractions of the compartment's height.
    Door(&'static [f64]),
}

/// A row of `columns` equal compartments between heights `y0` and `y1`.
struct Row {
    y0: f64,
    y1: f64,
    front: Front,
    columns: usize,
}

/// Builds receptacle parts in the local frame of bounds `b` (x across, y up from the floor,
/// z forward; the back at -depth/2).
struct Workshop<'a> {
    b: &'a OrientedBox,
    receptacle: usize,
    first_openable: usize,
    colour: [f32; 3],
    out: Built,
}

impl Workshop<'_> {
    /// A box spanning local [x0, x1] x [y0, y1] x [z0, z1].
    fn span(&self, x: [f64; 2], y: [f64; 2], z: [f64; 2]) -> OrientedBox {
        let r = self
            .b
            .rotate([0.5 * (x[0] + x[1]), 0.0, 0.5 * (z[0] + z[1])]);
        OrientedBox {
            center: [
                self.b.center[0] + r[0],
                0.5 * (y[0] + y[1]),
                self.b.center[2] + r[2],
            ],
            yaw: self.b.yaw,
            size: [x[1] - x[0], y[1] - y[0], z[1] - z[0]],
        }
    }

    fn solid(&mut self, x: [f64; 2], y: [f64; 2], z: [f64; 2]) {
        let part = self.span(x, y, z);
        self.out.parts.push(part);
    }

    /// A surface on top of local rectangle x, z at height y.
    fn surface(
        &mut self,
        x: [f64; 2],
        y: f64,
        z: [f64; 2],
        clearance: f64,
        openable: Option<usize>,
    ) {
        self.out.surfaces.push(Surface {
            receptacle: self.receptacle,
            rect: self.span(x, [y, y], z),
            clearance,
            openable,
        });
    }

    fn next_openable(&self) -> usize {
        self.first_openable + self.out.openables.len()
    }

    /// A case over local x in `x`, z in `z`, from height `base` up to the last row's top (the
    /// caller puts a board or top above it): side panels, back, a plinth below the first row,
    /// a floor board per row, column dividers, and each compartment's front.
    fn case(&mut self, x: [f64; 2], z: [f64; 2], base: f64, rows: &[Row], category: &str) {
        let top = rows.last().map_or(base, |r| r.y1);
        let first = rows.first().map_or(base, |r| r.y0);
        let inner = [x[0] + BOARD, x[1] - BOARD];
        self.solid([x[0], inner[0]], [base, top], z);
        self.solid([inner[1], x[1]], [base, top], z);
        self.solid(inner, [first, top], [z[0], z[0] + BOARD]);
        let body_z = [z[0] + BOARD, z[1]];
        self.solid(inner, [base, first + BOARD], body_z);
        for (i, row) in rows.iter().enumerate() {
            if i > 0 {
                self.solid(inner, [row.y0, row.y0 + BOARD], body_z);
            }
            let cy = [row.y0 + BOARD, row.y1];
            let pitch = (inner[1] - inner[0] + BOARD) / row.columns as f64;
            for c in 0..row.columns {
                let cx = [
                    inner[0] + c as f64 * pitch,
                    inner[0] + (c + 1) as f64 * pitch - BOARD,
                ];
                if c + 1 < row.columns {
                    self.solid([cx[1], cx[1] + BOARD], cy, body_z);
                }
                // Doors of a row open away from each other: the left half hinged left.
                let hinge_left = 2 * c < row.columns;
                self.compartment(cx, cy, body_z, row.front, hinge_left, category);
            }
        }
    }

    fn compartment(
        &mut self,
        cx: [f64; 2],
        cy: [f64; 2],
        cz: [f64; 2],
        front: Front,
        hinge_left: bool,
        category: &str,
    ) {
        let j = self.next_openable();
        let colour = self.colour.map(|c| c * 0.9);
        let (ox, oy) = ([cx[0] + GAP, cx[1] - GAP], [cy[0] + GAP, cy[1] - GAP]);
        match front {
            Front::Drawer => {
                let oz = [cz[0] + GAP, cz[1]];
                let wall = [oy[0] + TRAY, oy[0] + TRAY + 0.6 * (oy[1] - oy[0] - TRAY)];
                let inside_z = [oz[0], oz[1] - FRONT];
                let parts = vec![
                    self.span(ox, oy, [oz[1] - FRONT, oz[1]]),
                    self.span(ox, [oy[0], oy[0] + TRAY], inside_z),
                    self.span([ox[0], ox[0] + TRAY], wall, inside_z),
                    self.span([ox[1] - TRAY, ox[1]], wall, inside_z),
                    self.span([ox[0] + TRAY, ox[1] - TRAY], wall, [oz[0], oz[0] + TRAY]),
                ];
                let travel = 0.75 * (oz[1] - oz[0]);
                let bottom = oy[0] + TRAY;
                self.surface(
                    [ox[0] + TRAY + 0.005, ox[1] - TRAY - 0.005],
                    bottom,
                    [oz[0] + TRAY + 0.005, oz[1] - FRONT - 0.005],
                    cy[1] - bottom - 0.01,
                    Some(j),
                );
                self.out.reach = self.out.reach.max(travel);
                let outline = self.span(ox, oy, oz);
                self.out.openables.push(Openable {
                    receptacle: self.receptacle,
                    category: "drawer".into(),
                    motion: Motion::Slide {
                        direction: self.b.rotate([0.0, 0.0, 1.0]),
                        travel,
                    },
                    parts,
                    outline,
                    colour,
                    openness: 0.0,
                });
            }
            Front::Door(shelves) => {
                let panel = self.span(ox, oy, [cz[1] - FRONT, cz[1]]);
                let inside_z = [cz[0], cz[1] - FRONT - GAP];
                let mut levels = vec![cy[0]];
                for f in shelves {
                    let y = cy[0] + f * (cy[1] - cy[0]);
                    self.solid(cx, [y, y + BOARD], inside_z);
                    levels.push(y + BOARD);
                }
                for (k, &y) in levels.iter().enumerate() {
                    let ceiling = levels.get(k + 1).map_or(cy[1], |next| next - BOARD);
                    self.surface(
                        [cx[0] + 0.01, cx[1] - 0.01],
                        y,
                        [inside_z[0] + 0.01, inside_z[1] - 0.01],
                        ceiling - y - 0.01,
                        Some(j),
                    );
                }
                let (hx, swing) = if hinge_left {
                    (ox[0], -90.0)
                } else {
                    (ox[1], 90.0)
                };
                let r = self.b.rotate([hx, 0.0, cz[1]]);
                self.out.reach = self.out.reach.max(ox[1] - ox[0] + FRONT);
                self.out.openables.push(Openable {
                    receptacle: self.receptacle,
                    category: category.into(),
                    motion: Motion::Swing {
                        hinge: [self.b.center[0] + r[0], 0.0, self.b.center[2] + r[2]],
                        swing,
                    },
                    parts: vec![panel],
                    outline: panel,
                    colour,
                    openness: 0.0,
                });
            }
        }
    }
}

/// Microwave size on a counter: width, height, depth.
const MICROWAVE: [f64; 3] = [0.5, 0.3, 0.38];

/// The parts, surfaces and openables of a receptacle of `kind` with bounds `b`; `microwave`
/// puts one on a counter's right end.
fn build(
    kind: ReceptacleKind,
    b: &OrientedBox,
    index: usize,
    first_openable: usize,
    colour: [f32; 3],
    microwave: bool,
) -> Built {
    let (w, h, d) = (b.size[0], b.size[1], b.size[2]);
    let mut f = Workshop {
        b,
        receptacle: index,
        first_openable,
        colour,
        out: Built {
            parts: Vec::new(),
            surfaces: Vec::new(),
            openables: Vec::new(),
            reach: 0.0,
        },
    };
    let (xs, zs) = ([-w / 2.0, w / 2.0], [-d / 2.0, d / 2.0]);
    let board = 0.03;
    // A top board over the whole piece with a surface on it (inset 2 cm).
    let top = |f: &mut Workshop, x_hi: f64| {
        f.solid(xs, [h - board, h], zs);
        f.surface(
            [xs[0] + 0.02, x_hi - 0.02],
            h,
            [zs[0] + 0.02, zs[1] - 0.02],
            0.6,
            None,
        );
    };
    let columns = |width: f64, pitch: f64| ((width / pitch).round() as usize).max(1);
    match kind {
        ReceptacleKind::Table => {
            f.solid(xs, [h - board, h], zs);
            for (sx, sz) in [(-1.0, -1.0), (1.0, -1.0), (-1.0, 1.0), (1.0, 1.0)] {
                let (x, z) = (sx * (w / 2.0 - 0.05), sz * (d / 2.0 - 0.05));
                f.solid(
                    [x - 0.025, x + 0.025],
                    [0.0, h - board],
                    [z - 0.025, z + 0.025],
                );
            }
            f.surface(
                [xs[0] + 0.02, xs[1] - 0.02],
                h,
                [zs[0] + 0.02, zs[1] - 0.02],
                0.6,
                None,
            );
        }
        ReceptacleKind::Shelf => {
            let (_, _, _, levels) = kind.dims();
            let mut heights: Vec<f64> = levels.iter().map(|l| l * h).collect();
            heights.push(h);
            f.solid([xs[0], xs[0] + board], [0.0, h], zs);
            f.solid([xs[1] - board, xs[1]], [0.0, h], zs);
            f.solid(xs, [0.0, h], [zs[0], zs[0] + board]);
            for (i, &y) in heights.iter().enumerate() {
                f.solid(xs, [y - board, y], zs);
                let clearance = heights
                    .get(i + 1)
                    .map_or(0.5, |next| next - y - board - 0.01);
                // Inside the frame: clear of the side panels and the back.
                let inset = board + 0.01;
                f.surface(
                    [xs[0] + inset, xs[1] - inset],
                    y,
                    [zs[0] + inset + board, zs[1] - inset],
                    clearance,
                    None,
                );
            }
        }
        ReceptacleKind::Counter => {
            let n = columns(w, 0.5);
            let rows = [
                Row {
                    y0: 0.1,
                    y1: 0.68,
                    front: Front::Door(&[]),
                    columns: n,
                },
                Row {
                    y0: 0.68,
                    y1: h - board,
                    front: Front::Drawer,
                    columns: n,
                },
            ];
            f.case(xs, zs, 0.0, &rows, "cabinet");
            if microwave {
                let [mw, mh, md] = MICROWAVE;
                let mx = [xs[1] - 0.02 - mw, xs[1] - 0.02];
                let mz = [zs[1] - md, zs[1]];
                let row = [Row {
                    y0: h,
                    y1: h + mh - BOARD,
                    front: Front::Door(&[]),
                    columns: 1,
                }];
                f.case(mx, mz, h, &row, "microwave");
                f.solid(mx, [h + mh - BOARD, h + mh], mz);
                top(&mut f, mx[0] - 0.05);
            } else {
                top(&mut f, xs[1]);
            }
        }
        ReceptacleKind::Cabinet => {
            let rows = [Row {
                y0: 0.05,
                y1: h - board,
                front: Front::Door(&[0.5]),
                columns: if w > 0.7 { 2 } else { 1 },
            }];
            f.case(xs, zs, 0.0, &rows, "cabinet");
            top(&mut f, xs[1]);
        }
        ReceptacleKind::Dresser => {
            let n = if w >= 1.0 { 2 } else { 1 };
            let ys = [0.06, 0.31, 0.56, h - board];
            let rows: Vec<Row> = (0..3)
                .map(|i| Row {
                    y0: ys[i],
                    y1: ys[i + 1],
                    front: Front::Drawer,
                    columns: n,
                })
                .collect();
            f.case(xs, zs, 0.0, &rows, "drawer");
            top(&mut f, xs[1]);
        }
        ReceptacleKind::Desk => {
            let ys = [0.05, 0.38, h - board];
            let rows: Vec<Row> = (0..2)
                .map(|i| Row {
                    y0: ys[i],
                    y1: ys[i + 1],
                    front: Front::Drawer,
                    columns: 1,
                })
                .collect();
            f.case([xs[1] - 0.42, xs[1]], zs, 0.0, &rows, "drawer");
            for sz in [-1.0, 1.0] {
                let (x, z) = (xs[0] + 0.05, sz * (d / 2.0 - 0.05));
                f.solid(
                    [x - 0.025, x + 0.025],
                    [0.0, h - board],
                    [z - 0.025, z + 0.025],
                );
            }
            top(&mut f, xs[1]);
        }
        ReceptacleKind::Fridge => {
            let (_, _, _, shelves) = kind.dims();
            let rows = [Row {
                y0: 0.05,
                y1: h - board,
                front: Front::Door(shelves),
                columns: 1,
            }];
            f.case(xs, zs, 0.0, &rows, "fridge");
            // Its top is out of the camera's view: no surface there.
            f.solid(xs, [h - board, h], zs);
        }
        // Solid blocks with a usable top.
        ReceptacleKind::Bed | ReceptacleKind::Sofa => {
            f.solid(xs, [0.0, h], zs);
            f.surface(
                [xs[0] + 0.02, xs[1] - 0.02],
                h,
                [zs[0] + 0.02, zs[1] - 0.02],
                0.6,
                None,
            );
        }
    }
    f.out
}

/// Interior wall thickness.
pub const WALL_THICKNESS: f64 = 0.1;
/// Door openings: width and height.
const DOOR: (f64, f64) = (0.9, 2.1);

/// Generates the single room of `seed`.
pub fn generate(kind: RoomType, seed: u64) -> Room {
    let mut draw = Draw::new(seed, 1);
    let (lo, hi) = kind.floor();
    let size = [draw.range(lo, hi), draw.range(lo, hi)];
    let region = Region {
        kind,
        lo: [0.0; 2],
        hi: size,
    };
    furnish(size, vec![region], Vec::new(), &[], &mut draw)
}

/// Generates the house of `seed`: 2-4 rooms of distinct types side by side (two in a row, one
/// beside two stacked, or a 2x2 grid), each shared wall with one door.
pub fn generate_house(seed: u64) -> Room {
    let mut draw = Draw::new(seed, 1);
    let count = 2 + draw.index(3);
    let mut kinds = RoomType::ALL.to_vec();
    for i in (1..kinds.len()).rev() {
        kinds.swap(i, draw.index(i + 1));
    }
    let t = WALL_THICKNESS;
    let width = |k: RoomType, draw: &mut Draw| {
        let (lo, hi) = k.floor();
        draw.range(lo, hi)
    };
    let rect = |kind, x0: f64, z0: f64, x1: f64, z1: f64| Region {
        kind,
        lo: [x0, z0],
        hi: [x1, z1],
    };
    // Interior walls as (axis of the wall's normal, its low face, along-wall range); where
    // walls cross, the vertical one covers the crossing.
    let mut segments: Vec<(usize, f64, [f64; 2])> = Vec::new();
    let (size, regions) = match count {
        2 => {
            let (a, b) = (width(kinds[0], &mut draw), width(kinds[1], &mut draw));
            let d = draw.range(3.5, 5.5);
            segments.push((0, a, [0.0, d]));
            (
                [a + t + b, d],
                vec![
                    rect(kinds[0], 0.0, 0.0, a, d),
                    rect(kinds[1], a + t, 0.0, a + t + b, d),
                ],
            )
        }
        3 => {
            let (a, b) = (width(kinds[0], &mut draw), width(kinds[1], &mut draw));
            let d = draw.range(5.5, 7.5);
            let split = draw.range(0.4, 0.6) * d;
            segments.push((0, a, [0.0, split + t]));
            segments.push((0, a, [split + t, d]));
            segments.push((2, split, [a + t, a + t + b]));
            (
                [a + t + b, d],
                vec![
                    rect(kinds[0], 0.0, 0.0, a, d),
                    rect(kinds[1], a + t, 0.0, a + t + b, split),
                    rect(kinds[2], a + t, split + t, a + t + b, d),
                ],
            )
        }
        _ => {
            let (a, b) = (width(kinds[0], &mut draw), width(kinds[1], &mut draw));
            let d = draw.range(6.0, 8.5);
            let split = draw.range(0.4, 0.6) * d;
            segments.push((0, a, [0.0, split + t]));
            segments.push((0, a, [split + t, d]));
            segments.push((2, split, [0.0, a]));
            segments.push((2, split, [a + t, a + t + b]));
            (
                [a + t + b, d],
                vec![
                    rect(kinds[0], 0.0, 0.0, a, split),
                    rect(kinds[1], a + t, 0.0, a + t + b, split),
                    rect(kinds[2], 0.0, split + t, a, d),
                    rect(kinds[3], a + t, split + t, a + t + b, d),
                ],
            )
        }
    };
    // Each segment: a door somewhere along it, wall on either side, a lintel above.
    let mut walls = Vec::new();
    let mut doors = Vec::new();
    for (axis, face, [a, b]) in segments {
        let centre = draw.range(a + 0.2 + DOOR.0 / 2.0, b - 0.2 - DOOR.0 / 2.0);
        let (d0, d1) = (centre - DOOR.0 / 2.0, centre + DOOR.0 / 2.0);
        let piece = |lo: f64, hi: f64, y0: f64, y1: f64| {
            let (along, across) = ((lo + hi) / 2.0, face + t / 2.0);
            let (cx, cz, sx, sz) = if axis == 0 {
                (across, along, t, hi - lo)
            } else {
                (along, across, hi - lo, t)
            };
            OrientedBox {
                center: [cx, (y0 + y1) / 2.0, cz],
                yaw: 0.0,
                size: [sx, y1 - y0, sz],
            }
        };
        walls.push(piece(a, d0, 0.0, WALL_HEIGHT));
        walls.push(piece(d1, b, 0.0, WALL_HEIGHT));
        walls.push(piece(d0, d1, DOOR.1, WALL_HEIGHT));
        // Furniture keeps 0.8 m clear on both sides of the opening.
        let mut keep = piece(d0 - 0.1, d1 + 0.1, 0.0, DOOR.1);
        keep.size[axis] += 1.6;
        doors.push(keep);
    }
    furnish(size, regions, walls, &doors, &mut draw)
}

/// Share of openables open in the goal state (the rest closed), of a room's pickupables from
/// its room type's flat categories, and of flat objects coloured like the surface they lie
/// on (RoomR's credit card on a grey counter: colour alone cannot find it).
const OPEN_AT_GOAL: f64 = 0.3;
/// (Flat objects are moved more often than bulky ones, whose targets fit less often: 0.32 of
/// the room gives about 0.40 of the moves.)
const FLAT_SHARE: f64 = 0.32;
const LOW_CONTRAST: f64 = 0.35;

/// Places the receptacles of every region, clear of `keep_out`, draws the openables' goal
/// openness, and puts 7-18 objects (a house: 7-24) on the surfaces that are open then.
fn furnish(
    size: [f64; 2],
    regions: Vec<Region>,
    walls: Vec<OrientedBox>,
    keep_out: &[OrientedBox],
    draw: &mut Draw,
) -> Room {
    let mut room = Room {
        kind: regions[0].kind,
        size,
        regions,
        walls,
        receptacles: Vec::new(),
        surfaces: Vec::new(),
        openables: Vec::new(),
        objects: Vec::new(),
    };
    let mut microwave = false;
    for ri in 0..room.regions.len() {
        let region = room.regions[ri];
        let [x0, z0] = region.lo;
        let [x1, z1] = region.hi;
        for &(rkind, min, max) in region.kind.receptacles() {
            let count = min + draw.index(max - min + 1);
            for _ in 0..count {
                let ((w0, w1), h, (d0, d1), _) = rkind.dims();
                let (w, d) = (draw.range(w0, w1), draw.range(d0, d1));
                for _attempt in 0..200 {
                    let (center, yaw) = if rkind.against_wall() {
                        // Back to one of the region's four walls, facing into the room.
                        match draw.index(4) {
                            0 => (
                                [draw.range(x0 + w / 2.0, x1 - w / 2.0), z0 + d / 2.0 + 0.01],
                                0.0,
                            ),
                            1 => (
                                [draw.range(x0 + w / 2.0, x1 - w / 2.0), z1 - d / 2.0 - 0.01],
                                180.0,
                            ),
                            2 => (
                                [x0 + d / 2.0 + 0.01, draw.range(z0 + w / 2.0, z1 - w / 2.0)],
                                90.0,
                            ),
                            _ => (
                                [x1 - d / 2.0 - 0.01, draw.range(z0 + w / 2.0, z1 - w / 2.0)],
                                270.0,
                            ),
                        }
                    } else {
                        let yaw = if draw.index(2) == 0 { 0.0 } else { 90.0 };
                        (
                            [
                                draw.range(x0 + 0.8, x1 - 0.8),
                                draw.range(z0 + 0.8, z1 - 0.8),
                            ],
                            yaw,
                        )
                    };
                    let b = OrientedBox {
                        center: [center[0], h / 2.0, center[1]],
                        yaw,
                        size: [w, h, d],
                    };
                    if !within(&b, &region) || keep_out.iter().any(|k| k.intersects(&b, 1e-6)) {
                        continue;
                    }
                    // A kitchen's first counter wide enough carries the microwave.
                    let with_microwave = !microwave
                        && rkind == ReceptacleKind::Counter
                        && region.kind == RoomType::Kitchen
                        && w >= 1.3;
                    let shade = draw.range(0.35, 0.75) as f32;
                    let colour = [shade, shade * 0.85, shade * 0.7];
                    let built = build(
                        rkind,
                        &b,
                        room.receptacles.len(),
                        room.openables.len(),
                        colour,
                        with_microwave,
                    );
                    let piece = Receptacle {
                        kind: rkind,
                        region: ri,
                        bounds: b,
                        parts: built.parts,
                        colour,
                        reach: built.reach,
                    };
                    // What its doors and drawers sweep stays clear of other pieces and walls.
                    let swept = piece.swept();
                    let spaced = OrientedBox {
                        size: [
                            swept.size[0] + RECEPTACLE_GAP,
                            h,
                            swept.size[2] + RECEPTACLE_GAP,
                        ],
                        ..swept
                    };
                    if !within(&swept, &region)
                        || room
                            .receptacles
                            .iter()
                            .any(|r| r.swept().intersects(&spaced, 1e-6))
                        || keep_out.iter().any(|k| k.intersects(&swept, 1e-6))
                    {
                        continue;
                    }
                    room.receptacles.push(piece);
                    // In a house, no piece may cut a room off from the others.
                    if room.regions.len() > 1 && !every_region_reachable(&room) {
                        room.receptacles.pop();
                        continue;
                    }
                    microwave |= with_microwave;
                    room.surfaces.extend(built.surfaces);
                    room.openables.extend(built.openables);
                    break;
                }
            }
        }
    }
    for o in &mut room.openables {
        o.openness = if draw.unit() < OPEN_AT_GOAL {
            draw.range(OPEN_ENOUGH, 1.0)
        } else {
            0.0
        };
    }
    let openness = room.goal_openness();
    let open: Vec<(usize, Surface)> = (0..room.surfaces.len())
        .filter_map(|i| room.surface_at(i, &openness).map(|s| (i, s)))
        .collect();
    // RoomR's rooms hold 7-20 pickupables, 11-13 on average; houses up to 24.
    let target = if room.regions.len() > 1 {
        7 + draw.index(18)
    } else {
        // 7-18, mean 12.5 with a small spread: a split's 20 layouts keep the mean.
        7 + draw.index(4) + draw.index(4) + draw.index(4) + draw.index(3)
    };
    if open.is_empty() {
        return room;
    }
    let total_area: f64 = open.iter().map(|(_, s)| s.area()).sum();
    let mut attempts = 0;
    while room.objects.len() < target && attempts < 2000 {
        attempts += 1;
        // A surface, weighted by area; a category of its room's type.
        let mut pick = draw.range(0.0, total_area);
        let (surface, rect) = open
            .iter()
            .find(|(_, s)| {
                pick -= s.area();
                pick <= 0.0
            })
            .unwrap_or(&open[open.len() - 1]);
        let region = room.receptacles[rect.receptacle].region;
        let (bulky, flat) = room.regions[region].kind.categories();
        // Flat by quota rather than by coin: every room holds its share, so a split of 20
        // layouts does too.
        let flats = room.objects.iter().filter(|o| is_flat(o.pose.size)).count();
        let flat_quota = (flats as f64) < FLAT_SHARE * (room.objects.len() + 1) as f64;
        let names = if flat_quota { flat } else { bulky };
        let cat = category(names[draw.index(names.len())]);
        let colour = if flat_quota && draw.unit() < LOW_CONTRAST {
            let base = room.surface_colour(*surface);
            base.map(|c| (c + draw.range(-0.05, 0.05) as f32).clamp(0.0, 1.0))
        } else {
            cat.colours[draw.index(cat.colours.len())]
        };
        let scale = draw.range(0.95, 1.05);
        let size = cat.size.map(|v| v * scale);
        let yaw = draw.range(0.0, 360.0);
        let obstacles = room.objects.iter().map(|o| o.pose);
        if !room.in_view(rect, size) {
            continue;
        }
        if let Some(pose) = place_among(rect, size, yaw, draw, obstacles) {
            let n = room
                .objects
                .iter()
                .filter(|o| o.category == cat.name)
                .count();
            room.objects.push(RoomObject {
                name: format!("{}_{}", cat.name, n),
                category: cat.name.to_string(),
                shape: cat.shape,
                colour,
                pose,
                surface: *surface,
            });
        }
    }
    room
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
