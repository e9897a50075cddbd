//! The exploration trajectory (SPEC section 3): a deterministic coverage policy over the free
//! floor, identical in both stages (it depends only on the room's layout, which shuffles never
//! change). Positions on a 0.25 m grid, camera height 1.576 m, 90 degree turns.

use super::geometry::OrientedBox;
use super::render::CameraPose;
use super::room::Room;
use std::collections::BTreeSet;

pub const GRID: f64 = 0.25;
pub const CAMERA_HEIGHT: f64 = 1.576;
/// Clearance the agent keeps from walls and furniture.
const CLEARANCE: f64 = 0.3;

/// Free grid positions (cell centres) of the room's floor.
pub fn free_cells(room: &Room) -> Vec<[f64; 2]> {
    let (nx, nz) = (
        (room.size[0] / GRID) as usize,
        (room.size[1] / GRID) as usize,
    );
    let mut cells = Vec::new();
    for i in 0..nx {
        for k in 0..nz {
            let p = [(i as f64 + 0.5) * GRID, (k as f64 + 0.5) * GRID];
            let near_wall = p[0] < CLEARANCE
                || p[1] < CLEARANCE
                || p[0] > room.size[0] - CLEARANCE
                || p[1] > room.size[1] - CLEARANCE;
            let agent = OrientedBox {
                center: [p[0], 0.5, p[1]],
                yaw: 0.0,
                size: [2.0 * CLEARANCE, 1.0, 2.0 * CLEARANCE],
            };
            if !near_wall
                && !room
                    .receptacles
                    .iter()
                    .any(|r| r.swept().intersects(&agent, 0.0))
                && !room.walls.iter().any(|w| w.intersects(&agent, 0.0))
            {
                cells.push(p);
            }
        }
    }
    cells
}

/// The largest 4-connected set of free cells (grid indices): where the agent can walk.
pub fn largest_walkable_part(room: &Room) -> BTreeSet<(i64, i64)> {
    let mut left: BTreeSet<_> = free_cells(room).iter().map(|&c| cell_key(c)).collect();
    let mut largest = BTreeSet::new();
    while let Some(start) = left.pop_first() {
        let (mut part, mut stack) = (BTreeSet::from([start]), vec![start]);
        while let Some((i, k)) = stack.pop() {
            for n in [(i + 1, k), (i - 1, k), (i, k + 1), (i, k - 1)] {
                if left.remove(&n) {
                    part.insert(n);
                    stack.push(n);
                }
            }
        }
        if part.len() > largest.len() {
            largest = part;
        }
    }
    largest
}

/// The grid index of a cell centre.
pub fn cell_key(c: [f64; 2]) -> (i64, i64) {
    ((c[0] / GRID).floor() as i64, (c[1] / GRID).floor() as i64)
}

/// Whether the agent can walk into every room of a house from one connected stretch of floor.
pub fn every_region_reachable(room: &Room) -> bool {
    let part = largest_walkable_part(room);
    room.regions.iter().all(|r| {
        part.iter()
            .any(|&(i, k)| r.contains([(i as f64 + 0.5) * GRID, (k as f64 + 0.5) * GRID], 0.0))
    })
}

/// Up to `max_frames` camera poses: positions chosen by farthest-point sampling over the free
/// cells (starting from the one nearest the room's centre), at each the four 90 degree turns,
/// horizon 30 degrees down so that table tops and shelves are in view.
pub fn trajectory(room: &Room, max_frames: usize) -> Vec<CameraPose> {
    let cells = free_cells(room);
    if cells.is_empty() {
        return Vec::new();
    }
    let centre = [room.size[0] / 2.0, room.size[1] / 2.0];
    let dist2 = |a: [f64; 2], b: [f64; 2]| (a[0] - b[0]).powi(2) + (a[1] - b[1]).powi(2);
    let first = (0..cells.len())
        .min_by(|&a, &b| dist2(cells[a], centre).total_cmp(&dist2(cells[b], centre)))
        .unwrap_or(0);
    let positions = (max_frames / 4).max(1).min(cells.len());
    let mut chosen = vec![first];
    let mut nearest: Vec<f64> = cells.iter().map(|&c| dist2(c, cells[first])).collect();
    while chosen.len() < positions {
        // Ties go to the lower index: deterministic.
        let next = (0..cells.len()).fold(
            0,
            |best, i| if nearest[i] > nearest[best] { i } else { best },
        );
        chosen.push(next);
        for (i, n) in nearest.iter_mut().enumerate() {
            *n = n.min(dist2(cells[i], cells[next]));
        }
    }
    chosen
        .iter()
        .flat_map(|&i| {
            [0.0, 90.0, 180.0, 270.0].map(|yaw| CameraPose {
                position: [cells[i][0], CAMERA_HEIGHT, cells[i][1]],
                yaw,
                horizon: 30.0,
            })
        })
        .collect()
}
