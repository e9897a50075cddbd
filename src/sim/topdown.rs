//! `unshuffle show`: a room seen from above, with the goal and shuffled poses of the moved
//! objects and arrows from where each object is now to where it belongs; openables drawn
//! where their parts are in the shuffled state, those the shuffle opened or closed outlined
//! in red (start) and green (goal).

use super::episode::Episode;
use crate::error::Result;
use crate::raster::{Canvas, Rgb};
use std::path::Path;

/// Pixels per metre.
const SCALE: f64 = 120.0;
const MARGIN: f64 = 20.0;

fn rgb(c: [f32; 3]) -> Rgb {
    c.map(|v| (v.clamp(0.0, 1.0) * 255.0) as u8)
}

pub fn draw(episode: &Episode, path: &Path) -> Result<()> {
    let room = &episode.room;
    let (w, h) = (
        room.size[0] * SCALE + 2.0 * MARGIN,
        room.size[1] * SCALE + 2.0 * MARGIN,
    );
    let mut c = Canvas::new(w.ceil() as usize, h.ceil() as usize, [255, 255, 255]);
    // World (x, z) to pixels: x to the right, z up the picture (seen from above, y up).
    let px = |p: [f64; 2]| (MARGIN + p[0] * SCALE, h - MARGIN - p[1] * SCALE);
    let floor = [
        [0.0, 0.0],
        [room.size[0], 0.0],
        [room.size[0], room.size[1]],
        [0.0, room.size[1]],
    ]
    .map(px);
    c.fill_convex(&floor, [236, 232, 222]);
    c.outline(&floor, [40, 40, 40]);
    // Interior walls; the lintels above doors lighter, so the openings show.
    for w in &room.walls {
        let lintel = w.y_range().0 > 0.0;
        let shade = if lintel {
            [170, 170, 170]
        } else {
            [40, 40, 40]
        };
        c.fill_convex(&w.footprint().map(px), shade);
    }
    for r in &room.receptacles {
        let fp = r.bounds.footprint().map(px);
        c.fill_convex(&fp, rgb(r.colour));
        c.outline(&fp, [90, 90, 90]);
    }
    for (i, o) in episode.objects.iter().enumerate() {
        if o.openable.is_none() {
            continue;
        }
        let changed = episode.opened.contains(&i);
        let start = o.start.oriented_box().footprint().map(px);
        c.fill_convex(&start, rgb(o.colour));
        c.outline(&start, if changed { [220, 0, 0] } else { [90, 90, 90] });
        if changed {
            c.outline(&o.goal.oriented_box().footprint().map(px), [0, 160, 0]);
        }
    }
    for (i, o) in episode.objects.iter().enumerate() {
        if o.openable.is_some() {
            continue;
        }
        let moved = episode.moved.contains(&i);
        let goal = o.goal.oriented_box().footprint().map(px);
        c.fill_convex(&goal, rgb(o.colour));
        c.outline(&goal, if moved { [0, 160, 0] } else { [60, 60, 60] });
        if moved {
            let start = o.start.oriented_box().footprint().map(px);
            c.fill_convex(&start, rgb(o.colour));
            c.outline(&start, [220, 0, 0]);
            let (a, b) = (
                px([o.start.center[0], o.start.center[2]]),
                px([o.goal.center[0], o.goal.center[2]]),
            );
            c.arrow(a, b, 8.0, [220, 0, 0]);
        }
    }
    c.save_png(path)
}
