//! Where the agent can stand and walk: the free cells of a 0.25 m floor grid (clear of walls
//! and furniture by the agent's clearance) and their 4-connected parts.

use super::room::Room;
use crate::scene::geometry::OrientedBox;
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
