//! Shuffles (SPEC section 3, version 2): 1-5 changes per episode, uniform count, each a move
//! or an openness change, as RoomR's. About 47.5% of RoomR episodes hold one openness change
//! and none holds two, so an episode gets one with that probability. A move changes position
//! and may change yaw, is accepted only if iou_box_3d(goal, new) < 0.5 and the new pose
//! interpenetrates nothing; most moves go to another receptacle anywhere in the room.

use super::room::{place_among, Room, Surface, OPEN_ENOUGH};
use crate::rng::Draw;
use crate::scene::geometry::{iou_box_3d, OrientedBox};

/// Probability of an openness change in an episode (RoomR: 0.475 per episode).
const OPENNESS_CHANGE: f64 = 0.475;
/// Probability that a move stays on its receptacle (RoomR: 16-18% of moves under 0.5 m; a
/// move within a receptacle is often longer than that).
const SAME_RECEPTACLE: f64 = 0.28;
/// Probability that a move keeps the yaw (RoomR turns 53-65% of moved objects by > 10 deg).
const KEEP_YAW: f64 = 0.4;

/// The start state: every object's pose and every openable's openness, and what changed.
#[derive(Clone, Debug, PartialEq)]
pub struct Shuffle {
    pub start: Vec<OrientedBox>,
    /// Objects moved (ascending).
    pub moved: Vec<usize>,
    /// For each moved object, whether its new surface belongs to the same receptacle.
    pub same_receptacle: Vec<bool>,
    /// Start openness of every openable.
    pub openness: Vec<f64>,
    /// Openables whose openness changed (ascending).
    pub opened: Vec<usize>,
}

pub fn shuffle(room: &Room, seed: u64) -> Shuffle {
    let mut draw = Draw::new(seed, 2);
    let n = room.objects.len();
    let changes = 1 + draw.index(5);
    let mut openness = room.goal_openness();
    let mut opened = Vec::new();
    if draw.unit() < OPENNESS_CHANGE {
        // A drawer or door holding nothing (its contents would ride along) flips between
        // closed and open.
        let empty: Vec<usize> = (0..room.openables.len())
            .filter(|&j| {
                !room
                    .objects
                    .iter()
                    .any(|o| room.surfaces[o.surface].openable == Some(j))
            })
            .collect();
        if !empty.is_empty() {
            let j = empty[draw.index(empty.len())];
            openness[j] = if openness[j] >= OPEN_ENOUGH {
                0.0
            } else {
                draw.range(OPEN_ENOUGH, 1.0)
            };
            opened.push(j);
        }
    }
    let count = (changes - opened.len()).min(n);
    // Where a moved object may go: surfaces open in the start state, none inside the
    // openable that changed (undoing that change would carry the object off).
    let targets: Vec<Surface> = (0..room.surfaces.len())
        .filter(|&i| {
            room.surfaces[i]
                .openable
                .is_none_or(|j| !opened.contains(&j))
        })
        .filter_map(|i| room.surface_at(i, &openness))
        .collect();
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
        let same_receptacle = draw.unit() < SAME_RECEPTACLE;
        let candidates: Vec<&Surface> = targets
            .iter()
            .filter(|s| (s.receptacle == own) == same_receptacle && room.in_view(s, obj.pose.size))
            .collect();
        if candidates.is_empty() {
            continue;
        }
        // Of two surfaces drawn, the nearer: moves are room-wide, but uniform targets in our
        // largest rooms would go further than RoomR's (median 1.9-2.1 m).
        let dist = |s: &Surface| {
            (s.rect.center[0] - obj.pose.center[0]).hypot(s.rect.center[2] - obj.pose.center[2])
        };
        let (a, b) = (
            candidates[draw.index(candidates.len())],
            candidates[draw.index(candidates.len())],
        );
        let surface = if dist(a) <= dist(b) { a } else { b };
        let yaw = if draw.unit() < KEEP_YAW {
            obj.pose.yaw
        } else {
            draw.range(0.0, 360.0)
        };
        let others = start
            .iter()
            .enumerate()
            .filter(|&(j, _)| j != i)
            .map(|(_, p)| *p);
        if let Some(pose) = place_among(surface, obj.pose.size, yaw, &mut draw, others) {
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
        openness,
        opened,
    }
}
