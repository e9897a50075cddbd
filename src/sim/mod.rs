//! The synthetic RoomR-style rearrangement benchmark (SPEC section 3): rooms, shuffles and,
//! later, exploration and rendering.

pub mod catalog;
pub mod episode;
pub mod explore;
pub mod frames;
pub mod furniture;
pub mod layout;
pub mod navigation;
pub mod render;
pub mod room;
pub mod shuffle;
pub mod stats;
pub mod topdown;

#[cfg(test)]
mod tests {
    use super::catalog::RoomType;
    use super::layout::{generate, generate_house};
    use super::room::Room;
    use super::shuffle::shuffle;
    use crate::scene::geometry::iou_box_3d;

    /// 60 single rooms and 30 houses.
    fn rooms() -> impl Iterator<Item = (u64, Room)> {
        (0..90u64).map(|seed| {
            let room = if seed < 60 {
                generate(RoomType::ALL[seed as usize % 4], 1000 + seed, false)
            } else {
                generate_house(1000 + seed, false)
            };
            (seed, room)
        })
    }

    /// No object intersects another, a receptacle part or an openable's parts (goal openness),
    /// none floats (its bottom is its surface's height and its footprint lies on the surface as
    /// that surface is at the goal openness), all within the room; openables sweep clear of
    /// other pieces at every openness.
    #[test]
    fn every_generated_room_is_valid() {
        let (mut flat, mut in_openables) = (0usize, 0usize);
        for (seed, room) in rooms() {
            flat += room
                .objects
                .iter()
                .filter(|o| super::room::is_flat(o.pose.size))
                .count();
            in_openables += room
                .objects
                .iter()
                .filter(|o| room.surfaces[o.surface].openable.is_some())
                .count();
            let max = if room.regions.len() > 1 { 24 } else { 20 };
            assert!(
                (7..=max).contains(&room.objects.len()),
                "seed {seed}: {} objects",
                room.objects.len()
            );
            let openness = room.goal_openness();
            let solids = room.solids_at(&openness);
            for (i, o) in room.objects.iter().enumerate() {
                let s = room
                    .surface_at(o.surface, &openness)
                    .unwrap_or_else(|| panic!("seed {seed}: {} on a closed surface", o.name));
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
                assert!(
                    !solids.iter().any(|part| o.pose.intersects(part, 1e-6)),
                    "seed {seed}: {} inside furniture",
                    o.name
                );
            }
            for (i, a) in room.receptacles.iter().enumerate() {
                let region = &room.regions[a.region];
                assert!(
                    a.swept()
                        .footprint()
                        .iter()
                        .all(|&p| region.contains(p, 0.0)),
                    "seed {seed}: a {:?} outside its room",
                    a.kind
                );
                assert!(
                    !room.walls.iter().any(|w| w.intersects(&a.swept(), 1e-6)),
                    "seed {seed}: a {:?} in a wall",
                    a.kind
                );
                for b in &room.receptacles[i + 1..] {
                    assert!(
                        !a.swept().intersects(&b.swept(), 1e-6),
                        "seed {seed}: receptacles overlap"
                    );
                }
            }
            // Every moving part, at every openness, stays inside its receptacle's sweep and
            // clear of every other receptacle and of the objects that are not inside it.
            for (j, op) in room.openables.iter().enumerate() {
                let own = &room.receptacles[op.receptacle];
                for o in [0.0, 0.5, 1.0] {
                    for part in op.part.parts_at(o) {
                        for (r, other) in room.receptacles.iter().enumerate() {
                            if r != op.receptacle {
                                assert!(
                                    !other.parts.iter().any(|p| p.intersects(&part, 1e-6)),
                                    "seed {seed}: openable {j} hits a {:?}",
                                    other.kind
                                );
                            }
                        }
                        assert!(
                            part.footprint().iter().all(|&p| {
                                let s = own.swept();
                                let [lx, _, lz] = s.local([p[0], s.center[1], p[1]]);
                                lx.abs() <= 0.5 * s.size[0] + 0.03
                                    && lz.abs() <= 0.5 * s.size[2] + 0.03
                            }),
                            "seed {seed}: openable {j} leaves its sweep at {o}"
                        );
                        for ob in &room.objects {
                            let inside = room.surfaces[ob.surface].openable == Some(j);
                            assert!(
                                inside || !ob.pose.intersects(&part, 1e-6),
                                "seed {seed}: openable {j} at {o} hits {}",
                                ob.name
                            );
                        }
                    }
                }
            }
        }
        // The checks above covered many flat objects (cards, pens, cutlery) and objects
        // inside drawers, cabinets and fridges.
        assert!(
            flat > 200 && in_openables > 20,
            "{flat} flat, {in_openables} inside openables"
        );
    }

    /// In a house the agent can walk (0.25 m grid, 4-neighbour steps) within the largest
    /// connected stretch of free floor into every room, through the doors. (A few cells boxed
    /// in by furniture may be cut off, in houses as in single rooms.)
    #[test]
    fn every_room_of_a_house_is_reachable() {
        use super::navigation::{every_region_reachable, largest_walkable_part};
        for seed in 0..30u64 {
            let house = generate_house(5000 + seed, false);
            assert!((2..=4).contains(&house.regions.len()));
            assert!(every_region_reachable(&house), "seed {seed}");
            // Not by luck: closing the doors (lintels down to the floor) cuts the house apart.
            let closed = Room {
                walls: house
                    .walls
                    .iter()
                    .map(|w| crate::scene::geometry::OrientedBox {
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

    /// 1-5 changes, uniform; at most one openness change, flipping an empty openable between
    /// closed and at least half open; moves with IoU < 0.5 onto surfaces open in the start
    /// state, interpenetrating nothing there.
    #[test]
    fn every_accepted_shuffle_makes_1_to_5_changes_with_iou_below_half() {
        use super::room::OPEN_ENOUGH;
        let mut counts = [0usize; 6];
        let (mut opened, mut episodes) = (0usize, 0usize);
        for (seed, room) in rooms() {
            for k in 0..8u64 {
                let s = shuffle(&room, 77 + 100 * seed + k);
                let changes = s.moved.len() + s.opened.len();
                assert!((1..=5).contains(&changes), "seed {seed}: {changes} changes");
                counts[changes] += 1;
                episodes += 1;
                opened += s.opened.len();
                assert!(s.opened.len() <= 1);
                let goal = room.goal_openness();
                for (j, (&now, &was)) in s.openness.iter().zip(&goal).enumerate() {
                    if s.opened.contains(&j) {
                        assert!((now - was).abs() >= OPEN_ENOUGH);
                        assert!(now == 0.0 || now >= OPEN_ENOUGH);
                        assert!(!room
                            .objects
                            .iter()
                            .any(|o| room.surfaces[o.surface].openable == Some(j)));
                    } else {
                        assert_eq!(now, was);
                    }
                }
                let solids = room.solids_at(&s.openness);
                for (i, o) in room.objects.iter().enumerate() {
                    if s.moved.contains(&i) {
                        assert!(
                            iou_box_3d(&o.pose, &s.start[i]) < 0.5,
                            "seed {seed}: move of {} too small",
                            o.name
                        );
                        assert!(
                            !solids.iter().any(|p| p.intersects(&s.start[i], 1e-6)),
                            "seed {seed}: {} moved into furniture",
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
        }
        assert!(
            counts[1..].iter().all(|&c| c > episodes / 8),
            "change counts {counts:?}"
        );
        // RoomR: 0.475 per episode (720 episodes here: +-0.04 at two sigma).
        let rate = opened as f64 / episodes as f64;
        assert!(
            (0.4..=0.55).contains(&rate),
            "openness changes per episode {rate}"
        );
    }

    #[test]
    fn the_same_seed_gives_the_same_room_and_shuffle() {
        let a = generate(RoomType::Kitchen, 5, false);
        assert_eq!(a, generate(RoomType::Kitchen, 5, false));
        assert_ne!(a, generate(RoomType::Kitchen, 6, false));
        assert_eq!(shuffle(&a, 9), shuffle(&a, 9));
        let h = generate_house(5, false);
        assert_eq!(h, generate_house(5, false));
        assert_ne!(h, generate_house(6, false));
    }

    /// Twins keep the layout (size, furniture) and make several identical objects: over 20
    /// layouts, at least a third of the objects have an exact copy in their room, against
    /// almost none without.
    #[test]
    fn twins_keep_the_layout_and_copy_objects() {
        let copies = |r: &Room| {
            r.objects
                .iter()
                .enumerate()
                .filter(|(i, o)| {
                    r.objects.iter().enumerate().any(|(j, p)| {
                        *i != j
                            && (o.category.as_str(), o.colour, o.pose.size)
                                == (p.category.as_str(), p.colour, p.pose.size)
                    })
                })
                .count()
        };
        let (mut with, mut without, mut all) = (0, 0, 0);
        for seed in 0..20u64 {
            let kind = RoomType::ALL[seed as usize % 4];
            let (a, b) = (
                generate(kind, 7000 + seed, false),
                generate(kind, 7000 + seed, true),
            );
            assert_eq!((a.size, &a.receptacles), (b.size, &b.receptacles));
            assert_eq!(b, generate(kind, 7000 + seed, true));
            with += copies(&b);
            without += copies(&a);
            all += b.objects.len();
        }
        assert!(
            3 * with >= all && without * 20 < all,
            "{with} and {without} of {all}"
        );
    }
}
