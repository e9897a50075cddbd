//! Procedural rooms (SPEC section 3): a rectangular floor, receptacles made of solid parts with
//! their support surfaces, and 7-24 pickupable objects resting on those surfaces without
//! interpenetration. Everything is drawn from a seed.

use super::catalog::{category, ReceptacleKind, RoomType, Shape};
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
    /// The objects in their goal poses (in `episode.json` they are the episode's `objects`).
    #[serde(skip)]
    pub objects: Vec<RoomObject>,
}

fn within(b: &OrientedBox, region: &Region) -> bool {
    b.footprint().iter().all(|&p| region.contains(p, 0.0))
}

/// The solid parts and surfaces of a receptacle of `kind` with bounds `b`.
fn build(kind: ReceptacleKind, b: &OrientedBox, index: usize) -> (Vec<OrientedBox>, Vec<Surface>) {
    let (w, h, d) = (b.size[0], b.size[1], b.size[2]);
    let at = |local: [f64; 3], size: [f64; 3]| {
        let r = b.rotate(local);
        OrientedBox {
            center: [b.center[0] + r[0], r[1], b.center[2] + r[2]],
            yaw: b.yaw,
            size,
        }
    };
    let surface = |y: f64, clearance: f64, inset: f64| Surface {
        receptacle: index,
        rect: at([0.0, y, 0.0], [w - 2.0 * inset, 0.0, d - 2.0 * inset]),
        clearance,
    };
    let board = 0.03;
    match kind {
        ReceptacleKind::Table => {
            let mut parts = vec![at([0.0, h - board / 2.0, 0.0], [w, board, d])];
            for (sx, sz) in [(-1.0, -1.0), (1.0, -1.0), (-1.0, 1.0), (1.0, 1.0)] {
                parts.push(at(
                    [
                        sx * (w / 2.0 - 0.05),
                        (h - board) / 2.0,
                        sz * (d / 2.0 - 0.05),
                    ],
                    [0.05, h - board, 0.05],
                ));
            }
            (parts, vec![surface(h, 0.6, 0.02)])
        }
        ReceptacleKind::Shelf => {
            let (_, _, _, levels) = kind.dims();
            let mut heights: Vec<f64> = levels.iter().map(|f| f * h).collect();
            heights.push(h);
            let mut parts = vec![
                at([-(w - board) / 2.0, h / 2.0, 0.0], [board, h, d]),
                at([(w - board) / 2.0, h / 2.0, 0.0], [board, h, d]),
                at([0.0, h / 2.0, -(d - board) / 2.0], [w, h, board]),
            ];
            let mut surfaces = Vec::new();
            for (i, &y) in heights.iter().enumerate() {
                parts.push(at([0.0, y - board / 2.0, 0.0], [w, board, d]));
                let clearance = heights
                    .get(i + 1)
                    .map_or(0.5, |next| next - y - board - 0.01);
                // Inside the frame: clear of the side panels and the back.
                let mut s = surface(y, clearance, board + 0.01);
                s.rect.size[2] -= board;
                let shift = b.rotate([0.0, 0.0, board / 2.0]);
                s.rect.center[0] += shift[0];
                s.rect.center[2] += shift[2];
                surfaces.push(s);
            }
            (parts, surfaces)
        }
        // Solid blocks with a usable top.
        _ => (
            vec![at([0.0, h / 2.0, 0.0], [w, h, d])],
            vec![surface(h, 0.6, 0.02)],
        ),
    }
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

/// Places the receptacles of every region, clear of `keep_out`, and 7-24 objects on their
/// surfaces.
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
        objects: Vec::new(),
    };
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
                    let spaced = OrientedBox {
                        size: [w + RECEPTACLE_GAP, h, d + RECEPTACLE_GAP],
                        ..b
                    };
                    if !within(&b, &region)
                        || room
                            .receptacles
                            .iter()
                            .any(|r| r.bounds.intersects(&spaced, 1e-6))
                        || keep_out.iter().any(|k| k.intersects(&b, 1e-6))
                    {
                        continue;
                    }
                    let (parts, surf) = build(rkind, &b, room.receptacles.len());
                    let shade = draw.range(0.35, 0.75) as f32;
                    room.receptacles.push(Receptacle {
                        kind: rkind,
                        region: ri,
                        bounds: b,
                        parts,
                        colour: [shade, shade * 0.85, shade * 0.7],
                    });
                    // In a house, no piece may cut a room off from the others.
                    if room.regions.len() > 1 && !every_region_reachable(&room) {
                        room.receptacles.pop();
                        continue;
                    }
                    room.surfaces.extend(surf);
                    break;
                }
            }
        }
    }
    let target = 7 + draw.index(18);
    let total_area: f64 = room.surfaces.iter().map(Surface::area).sum();
    let mut attempts = 0;
    while room.objects.len() < target && attempts < 2000 {
        attempts += 1;
        // A surface, weighted by area; a category of its room's type.
        let mut pick = draw.range(0.0, total_area);
        let surface = room
            .surfaces
            .iter()
            .position(|s| {
                pick -= s.area();
                pick <= 0.0
            })
            .unwrap_or(room.surfaces.len() - 1);
        let region = room.receptacles[room.surfaces[surface].receptacle].region;
        let categories = room.regions[region].kind.categories();
        let cat = category(categories[draw.index(categories.len())]);
        let colour = cat.colours[draw.index(cat.colours.len())];
        let scale = draw.range(0.95, 1.05);
        let size = cat.size.map(|v| v * scale);
        if let Some(pose) = place(&room, surface, size, draw.range(0.0, 360.0), draw, &[]) {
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
                surface,
            });
        }
    }
    room
}

/// A free pose of an object of `size` and `yaw` resting on surface `surface`, avoiding every
/// object of the room except those listed in `ignore`; `None` after 50 tries.
pub fn place(
    room: &Room,
    surface: usize,
    size: [f64; 3],
    yaw: f64,
    draw: &mut Draw,
    ignore: &[usize],
) -> Option<OrientedBox> {
    place_among(
        room,
        surface,
        size,
        yaw,
        draw,
        &mut room
            .objects
            .iter()
            .enumerate()
            .filter(|(i, _)| !ignore.contains(i))
            .map(|(_, o)| o.pose),
    )
}

/// [`place`] against an explicit list of obstacles.
pub fn place_among(
    room: &Room,
    surface: usize,
    size: [f64; 3],
    yaw: f64,
    draw: &mut Draw,
    obstacles: &mut dyn Iterator<Item = OrientedBox>,
) -> Option<OrientedBox> {
    let s = &room.surfaces[surface];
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
