//! The synthetic RoomR-style rearrangement benchmark (SPEC section 3): rooms, shuffles and,
//! later, exploration and rendering.

pub mod catalog;
pub mod episode;
pub mod explore;
pub mod frames;
pub mod geometry;
pub mod render;
pub mod room;
pub mod shuffle;
pub mod topdown;

use crate::bridge::random::{key_of, philox4x32_10};

/// A seeded stream of uniform draws (Philox: the same seed gives the same room everywhere).
pub struct Draw {
    key: [u32; 2],
    stream: u32,
    counter: u32,
}

impl Draw {
    /// Streams of one seed are independent (rooms use 1, shuffles 2).
    pub fn new(seed: u64, stream: u32) -> Self {
        Self {
            key: key_of(seed),
            stream,
            counter: 0,
        }
    }

    /// Uniform in [0, 1) with 53 random bits.
    pub fn unit(&mut self) -> f64 {
        let r = philox4x32_10([self.counter, self.stream, 0, 0], self.key);
        self.counter += 1;
        ((r[0] as u64) << 21 ^ (r[1] as u64 >> 11)) as f64 / (1u64 << 53) as f64
    }

    pub fn range(&mut self, lo: f64, hi: f64) -> f64 {
        lo + (hi - lo) * self.unit()
    }

    /// Uniform in 0..n (n > 0).
    pub fn index(&mut self, n: usize) -> usize {
        ((self.unit() * n as f64) as usize).min(n.saturating_sub(1))
    }
}

#[cfg(test)]
mod tests {
    use super::catalog::RoomType;
    use super::geometry::iou_box_3d;
    use super::room::{generate, generate_house, Room};
    use super::shuffle::shuffle;

    /// 60 single rooms and 30 houses.
    fn rooms() -> impl Iterator<Item = (u64, Room)> {
        (0..90u64).map(|seed| {
            let room = if seed < 60 {
                generate(RoomType::ALL[seed as usize % 4], 1000 + seed)
            } else {
                generate_house(1000 + seed)
            };
            (seed, room)
        })
    }

    /// No object intersects another or a receptacle part, none floats (its bottom is its
    /// surface's height and its footprint lies on the surface), all within the room.
    #[test]
    fn every_generated_room_is_valid() {
        for (seed, room) in rooms() {
            assert!(
                (7..=24).contains(&room.objects.len()),
                "seed {seed}: {} objects",
                room.objects.len()
            );
            for (i, o) in room.objects.iter().enumerate() {
                let s = &room.surfaces[o.surface];
                let bottom = o.pose.y_range().0;
                assert!(
                    (bottom - s.y()).abs() < 1e-9,
                    "seed {seed}: {} floats",
                    o.name
                );
                assert!(
                    s.holds(&o.pose, -1e-9),
                    "seed {seed}: {} overhangs its surface",
                    o.name
                );
                assert!(
                    o.pose.size[1] <= s.clearance + 1e-9,
                    "seed {seed}: {} too tall",
                    o.name
                );
                let region = &room.regions[room.receptacles[s.receptacle].region];
                assert!(
                    o.pose.footprint().iter().all(|&p| region.contains(p, 1e-9)),
                    "seed {seed}: {} outside its room",
                    o.name
                );
                for (j, other) in room.objects.iter().enumerate().skip(i + 1) {
                    assert!(
                        !o.pose.intersects(&other.pose, 1e-6),
                        "seed {seed}: {} and {} intersect",
                        o.name,
                        room.objects[j].name
                    );
                }
                for r in &room.receptacles {
                    for part in &r.parts {
                        assert!(
                            !o.pose.intersects(part, 1e-6),
                            "seed {seed}: {} inside a {:?}",
                            o.name,
                            r.kind
                        );
                    }
                }
            }
            for (i, a) in room.receptacles.iter().enumerate() {
                let region = &room.regions[a.region];
                assert!(
                    a.bounds
                        .footprint()
                        .iter()
                        .all(|&p| region.contains(p, 0.0)),
                    "seed {seed}: a {:?} outside its room",
                    a.kind
                );
                assert!(
                    !room.walls.iter().any(|w| w.intersects(&a.bounds, 1e-6)),
                    "seed {seed}: a {:?} in a wall",
                    a.kind
                );
                for b in &room.receptacles[i + 1..] {
                    assert!(
                        !a.bounds.intersects(&b.bounds, 1e-6),
                        "seed {seed}: receptacles overlap"
                    );
                }
            }
        }
    }

    /// In a house the agent can walk (0.25 m grid, 4-neighbour steps) within the largest
    /// connected stretch of free floor into every room, through the doors. (A few cells boxed
    /// in by furniture may be cut off, in houses as in single rooms.)
    #[test]
    fn every_room_of_a_house_is_reachable() {
        use super::explore::{every_region_reachable, largest_walkable_part};
        for seed in 0..30u64 {
            let house = generate_house(5000 + seed);
            assert!((2..=4).contains(&house.regions.len()));
            assert!(every_region_reachable(&house), "seed {seed}");
            // Not by luck: closing the doors (lintels down to the floor) cuts the house apart.
            let closed = Room {
                walls: house
                    .walls
                    .iter()
                    .map(|w| super::geometry::OrientedBox {
                        center: [w.center[0], 1.3, w.center[2]],
                        size: [w.size[0], 2.6, w.size[2]],
                        ..*w
                    })
                    .collect(),
                ..house.clone()
            };
            assert!(!every_region_reachable(&closed), "seed {seed}");
            assert!(largest_walkable_part(&closed).len() < largest_walkable_part(&house).len());
        }
    }

    #[test]
    fn every_accepted_shuffle_moves_1_to_5_objects_with_iou_below_half() {
        let mut counts = [0usize; 6];
        for (seed, room) in rooms() {
            let s = shuffle(&room, 77 + seed);
            assert!(
                (1..=5).contains(&s.moved.len()),
                "seed {seed}: {} moves",
                s.moved.len()
            );
            counts[s.moved.len()] += 1;
            for (i, o) in room.objects.iter().enumerate() {
                if s.moved.contains(&i) {
                    assert!(
                        iou_box_3d(&o.pose, &s.start[i]) < 0.5,
                        "seed {seed}: move of {} too small",
                        o.name
                    );
                } else {
                    assert_eq!(o.pose, s.start[i]);
                }
                for j in i + 1..room.objects.len() {
                    assert!(
                        !s.start[i].intersects(&s.start[j], 1e-6),
                        "seed {seed}: shuffled objects intersect"
                    );
                }
            }
        }
        assert!(counts[1..].iter().all(|&c| c > 0), "move counts {counts:?}");
    }

    #[test]
    fn the_same_seed_gives_the_same_room_and_shuffle() {
        let a = generate(RoomType::Kitchen, 5);
        assert_eq!(a, generate(RoomType::Kitchen, 5));
        assert_ne!(a, generate(RoomType::Kitchen, 6));
        assert_eq!(shuffle(&a, 9), shuffle(&a, 9));
        let h = generate_house(5);
        assert_eq!(h, generate_house(5));
        assert_ne!(h, generate_house(6));
    }
}
