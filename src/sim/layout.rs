//! Room and house generation: the floor plan (one room, or 2-4 rooms with doors), then its
//! receptacles, openables and objects, from one seed.

use super::catalog::{category, ReceptacleKind, RoomType};
use super::furniture::build;
use super::navigation::every_region_reachable;
use super::room::{
    is_flat, place_among, Receptacle, Region, Room, RoomObject, Surface, OPEN_ENOUGH,
    RECEPTACLE_GAP, WALL_HEIGHT,
};
use crate::rng::Draw;
use crate::scene::geometry::OrientedBox;

fn within(b: &OrientedBox, region: &Region) -> bool {
    b.footprint().iter().all(|&p| region.contains(p, 0.0))
}

/// Interior wall thickness.
pub const WALL_THICKNESS: f64 = 0.1;
/// Door openings: width and height.
const DOOR: (f64, f64) = (0.9, 2.1);

/// Generates the single room of `seed`; with `twins`, objects that copy others (`furnish`).
pub fn generate(kind: RoomType, seed: u64, twins: bool) -> Room {
    let mut draw = Draw::new(seed, 1);
    let (lo, hi) = kind.floor();
    let size = [draw.range(lo, hi), draw.range(lo, hi)];
    let region = Region {
        kind,
        lo: [0.0; 2],
        hi: size,
    };
    furnish(size, vec![region], Vec::new(), &[], twins, &mut draw)
}

/// Generates the house of `seed`: 2-4 rooms of distinct types side by side (two in a row, one
/// beside two stacked, or a 2x2 grid), each shared wall with one door.
pub fn generate_house(seed: u64, twins: bool) -> Room {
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
    furnish(size, regions, walls, &doors, twins, &mut draw)
}

/// Share of openables open in the goal state (the rest closed), of a room's pickupables from
/// its room type's flat categories, and of flat objects coloured like the surface they lie
/// on (RoomR's credit card on a grey counter: colour alone cannot find it).
const OPEN_AT_GOAL: f64 = 0.3;
/// (Flat objects are moved more often than bulky ones, whose targets fit less often: 0.32 of
/// the room gives about 0.40 of the moves.)
const FLAT_SHARE: f64 = 0.32;
const LOW_CONTRAST: f64 = 0.35;
/// With twins, each object after the first copies one already placed with this chance.
const TWIN_SHARE: f64 = 0.5;

/// Places the receptacles of every region, clear of `keep_out`, draws the openables' goal
/// openness, and puts 7-18 objects (a house: 7-24) on the surfaces that are open then. With
/// `twins` (the results issue's scenes of several identical objects), each object after the
/// first is, at `TWIN_SHARE`, an exact copy of one already placed (category, colour, size)
/// put elsewhere; without, the draws are those of the benchmark as it was made.
fn furnish(
    size: [f64; 2],
    regions: Vec<Region>,
    walls: Vec<OrientedBox>,
    keep_out: &[OrientedBox],
    twins: bool,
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
        let twin = (twins && !room.objects.is_empty() && draw.unit() < TWIN_SHARE)
            .then(|| room.objects[draw.index(room.objects.len())].clone());
        let (name, shape, colour, size) = match twin {
            Some(t) => (t.category, t.shape, t.colour, t.pose.size),
            None => {
                let region = room.receptacles[rect.receptacle].region;
                let (bulky, flat) = room.regions[region].kind.categories();
                // Flat by quota rather than by coin: every room holds its share, so a split
                // of 20 layouts does too.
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
                (
                    cat.name.to_string(),
                    cat.shape,
                    colour,
                    cat.size.map(|v| v * scale),
                )
            }
        };
        let yaw = draw.range(0.0, 360.0);
        let obstacles = room.objects.iter().map(|o| o.pose);
        if !room.in_view(rect, size) {
            continue;
        }
        if let Some(pose) = place_among(rect, size, yaw, draw, obstacles) {
            let n = room.objects.iter().filter(|o| o.category == name).count();
            room.objects.push(RoomObject {
                name: format!("{name}_{n}"),
                category: name,
                shape,
                colour,
                pose,
                surface: *surface,
            });
        }
    }
    room
}
