//! The exploration trajectory (SPEC section 3): a deterministic coverage policy over the free
//! floor, identical in both stages (it depends only on the room's layout, which shuffles never
//! change). Positions on a 0.25 m grid, camera height 1.576 m, 90 degree turns.

use super::navigation::free_cells;
pub use super::navigation::CAMERA_HEIGHT;
use super::room::Room;
use crate::scene::camera::CameraPose;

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
