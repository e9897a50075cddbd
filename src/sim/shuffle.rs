//! Shuffles (SPEC section 3): 1-5 objects moved, uniform count; a move changes position and may
//! change yaw, is accepted only if iou_box_3d(goal, new) < 0.5 and the new pose interpenetrates
//! nothing; targets may be on the same receptacle or another one.

use super::geometry::{iou_box_3d, OrientedBox};
use super::room::{place_among, Room};
use super::Draw;

/// The start pose of every object, and which objects moved (ascending).
#[derive(Clone, Debug, PartialEq)]
pub struct Shuffle {
    pub start: Vec<OrientedBox>,
    pub moved: Vec<usize>,
    /// For each moved object, whether its new surface belongs to the same receptacle.
    pub same_receptacle: Vec<bool>,
}

pub fn shuffle(room: &Room, seed: u64) -> Shuffle {
    let mut draw = Draw::new(seed, 2);
    let n = room.objects.len();
    let count = (1 + draw.index(5)).min(n);
    let mut start: Vec<OrientedBox> = room.objects.iter().map(|o| o.pose).collect();
    let mut moved = Vec::new();
    let mut same = Vec::new();
    let mut tries = 0;
    while moved.len() < count && tries < 200 {
        tries += 1;
        let i = draw.index(n);
        if moved.contains(&i) {
            continue;
        }
        let obj = &room.objects[i];
        let own = room.surfaces[obj.surface].receptacle;
        let same_receptacle = draw.index(2) == 0;
        let candidates: Vec<usize> = (0..room.surfaces.len())
            .filter(|&s| (room.surfaces[s].receptacle == own) == same_receptacle)
            .collect();
        if candidates.is_empty() {
            continue;
        }
        let surface = candidates[draw.index(candidates.len())];
        let yaw = if draw.index(2) == 0 {
            obj.pose.yaw
        } else {
            draw.range(0.0, 360.0)
        };
        let others: Vec<OrientedBox> = start
            .iter()
            .enumerate()
            .filter(|&(j, _)| j != i)
            .map(|(_, p)| *p)
            .collect();
        if let Some(pose) = place_among(
            room,
            surface,
            obj.pose.size,
            yaw,
            &mut draw,
            &mut others.into_iter(),
        ) {
            if iou_box_3d(&obj.pose, &pose) < 0.5 {
                start[i] = pose;
                moved.push(i);
                same.push(same_receptacle);
            }
        }
    }
    let mut order: Vec<usize> = (0..moved.len()).collect();
    order.sort_by_key(|&k| moved[k]);
    Shuffle {
        start,
        moved: order.iter().map(|&k| moved[k]).collect(),
        same_receptacle: order.iter().map(|&k| same[k]).collect(),
    }
}
