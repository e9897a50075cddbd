//! Procedural rooms (SPEC section 3): a rectangular floor, receptacles made of solid parts with
//! their support surfaces, and 7-24 pickupable objects resting on those surfaces without
//! interpenetration. Everything is drawn from a seed.

use super::catalog::{category, ReceptacleKind, RoomType, Shape};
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

#[derive(Clone, Debug, PartialEq, Serialize, Deserialize)]
pub struct Room {
    pub kind: RoomType,
    /// Floor extent along x and z; the floor spans [0, size[0]] x [0, size[1]].
    pub size: [f64; 2],
    pub receptacles: Vec<Receptacle>,
    pub surfaces: Vec<Surface>,
    /// The objects in their goal poses (in `episode.json` they are the episode's `objects`).
    #[serde(skip)]
    pub objects: Vec<RoomObject>,
}

fn within_floor(b: &OrientedBox, size: [f64; 2], margin: f64) -> bool {
    b.footprint().iter().all(|p| {
        p[0] >= margin && p[0] <= size[0] - margin && p[1] >= margin && p[1] <= size[1] - margin
    })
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

/// Generates the room of `seed`.
pub fn generate(kind: RoomType, seed: u64) -> Room {
    let mut draw = Draw::new(seed, 1);
    let (lo, hi) = kind.floor();
    let size = [draw.range(lo, hi), draw.range(lo, hi)];
    let mut receptacles: Vec<Receptacle> = Vec::new();
    let mut surfaces: Vec<Surface> = Vec::new();
    for &(rkind, min, max) in kind.receptacles() {
        let count = min + draw.index(max - min + 1);
        for _ in 0..count {
            let ((w0, w1), h, (d0, d1), _) = rkind.dims();
            let (w, d) = (draw.range(w0, w1), draw.range(d0, d1));
            for _attempt in 0..200 {
                let b = if rkind.against_wall() {
                    // Back to one of the four walls, facing into the room.
                    match draw.index(4) {
                        0 => OrientedBox {
                            center: [
                                draw.range(w / 2.0, size[0] - w / 2.0),
                                h / 2.0,
                                d / 2.0 + 0.01,
                            ],
                            yaw: 0.0,
                            size: [w, h, d],
                        },
                        1 => OrientedBox {
                            center: [
                                draw.range(w / 2.0, size[0] - w / 2.0),
                                h / 2.0,
                                size[1] - d / 2.0 - 0.01,
                            ],
                            yaw: 180.0,
                            size: [w, h, d],
                        },
                        2 => OrientedBox {
                            center: [
                                d / 2.0 + 0.01,
                                h / 2.0,
                                draw.range(w / 2.0, size[1] - w / 2.0),
                            ],
                            yaw: 90.0,
                            size: [w, h, d],
                        },
                        _ => OrientedBox {
                            center: [
                                size[0] - d / 2.0 - 0.01,
                                h / 2.0,
                                draw.range(w / 2.0, size[1] - w / 2.0),
                            ],
                            yaw: 270.0,
                            size: [w, h, d],
                        },
                    }
                } else {
                    let yaw = if draw.index(2) == 0 { 0.0 } else { 90.0 };
                    OrientedBox {
                        center: [
                            draw.range(0.8, size[0] - 0.8),
                            h / 2.0,
                            draw.range(0.8, size[1] - 0.8),
                        ],
                        yaw,
                        size: [w, h, d],
                    }
                };
                let spaced = OrientedBox {
                    size: [w + RECEPTACLE_GAP, h, d + RECEPTACLE_GAP],
                    ..b
                };
                if !within_floor(&b, size, 0.0)
                    || receptacles
                        .iter()
                        .any(|r| r.bounds.intersects(&spaced, 1e-6))
                {
                    continue;
                }
                let (parts, surf) = build(rkind, &b, receptacles.len());
                let shade = draw.range(0.35, 0.75) as f32;
                receptacles.push(Receptacle {
                    kind: rkind,
                    bounds: b,
                    parts,
                    colour: [shade, shade * 0.85, shade * 0.7],
                });
                surfaces.extend(surf);
                break;
            }
        }
    }
    let mut room = Room {
        kind,
        size,
        receptacles,
        surfaces,
        objects: Vec::new(),
    };
    let target = 7 + draw.index(18);
    let categories = kind.categories();
    let total_area: f64 = room.surfaces.iter().map(Surface::area).sum();
    let mut attempts = 0;
    while room.objects.len() < target && attempts < 2000 {
        attempts += 1;
        let cat = category(categories[draw.index(categories.len())]);
        let colour = cat.colours[draw.index(cat.colours.len())];
        let scale = draw.range(0.95, 1.05);
        let size = cat.size.map(|v| v * scale);
        // A surface, weighted by area.
        let mut pick = draw.range(0.0, total_area);
        let surface = room
            .surfaces
            .iter()
            .position(|s| {
                pick -= s.area();
                pick <= 0.0
            })
            .unwrap_or(room.surfaces.len() - 1);
        if let Some(pose) = place(&room, surface, size, draw.range(0.0, 360.0), &mut draw, &[]) {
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
