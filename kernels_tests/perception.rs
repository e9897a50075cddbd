//! Perception: fusion, voxel differencing and openness recognition, the WGSL on the software adapter
//! against the native twin and f64 references, and the behaviour SPEC section 4 asks for.

use crate::common::*;
use rand::Rng;
use unshuffle::episodes::scene;
use unshuffle::perception::difference::{
    difference, near_occupied, occupancy, DiffParams, Grid, Rule, SEEN_THROUGH,
};
use unshuffle::perception::fuse::{fuse_dense, Fused};
use unshuffle::perception::pipeline::{observe, Settings};
use unshuffle::perception::register::{common_motion_removed, pose_error, register};
use unshuffle::scene::camera::{CameraPose, Intrinsics};
use unshuffle::scene::frames::{Stage, StageFrames};
use unshuffle::sim::episode::{Episode, Split, MAX_FRAMES};
use unshuffle::sim::explore::trajectory;
use unshuffle::sim::frames::render_stage;
use unshuffle::Device;

/// Random frames of odd sizes: depths in 0.3..6 m with some 0, NaN and inf, random poses.
fn random_frames(rng: &mut rand::rngs::StdRng, f: usize, h: usize, w: usize) -> StageFrames {
    let depth = (0..f * h * w)
        .map(|_| match rng.random_range(0..40) {
            0 => 0.0,
            1 => f32::NAN,
            2 => f32::INFINITY,
            _ => rng.random_range(0.3..6.0),
        })
        .collect();
    let poses = (0..f)
        .map(|_| {
            CameraPose {
                position: [
                    rng.random_range(0.0..5.0),
                    1.576,
                    rng.random_range(0.0..5.0),
                ],
                yaw: rng.random_range(0.0..360.0),
                horizon: rng.random_range(-30.0..60.0),
            }
            .matrix()
        })
        .collect();
    depth_frames(depth, poses, h, w)
}

/// The f64 back-projection of SPEC section 4, (x, y, z, valid) per pixel.
fn fuse_reference(fr: &StageFrames, k: &Intrinsics) -> Vec<f64> {
    let mut out = Vec::new();
    for f in 0..fr.frames {
        let m = fr.poses[f];
        for v in 0..fr.height {
            for u in 0..fr.width {
                let d = fr.depth[(f * fr.height + v) * fr.width + u] as f64;
                if !(d.is_finite() && d > 0.0) {
                    out.extend([0.0; 4]);
                    continue;
                }
                let c = [
                    (u as f64 + 0.5 - k.cx) / k.fx * d,
                    -(v as f64 + 0.5 - k.cy) / k.fy * d,
                    d,
                    1.0,
                ];
                for r in 0..3 {
                    out.push((0..4).map(|j| m[r][j] as f64 * c[j]).sum());
                }
                out.push(1.0);
            }
        }
    }
    out
}

fn check_fuse(dev: &Device, name: &str) {
    for (f, h, w) in [(1, 1, 1), (3, 13, 17), (5, 31, 9)] {
        let (mut rng, seed) = rng(&format!("fuse {name} {f}x{h}x{w}"));
        let fr = random_frames(&mut rng, f, h, w);
        let k = Intrinsics::with_fov(w as u32, h as u32, rng.random_range(60.0..100.0));
        let fused = fuse_dense(dev, &fr, &k).unwrap();
        let got = dev.to_vec(&fused.points).unwrap();
        let want = fuse_reference(&fr, &k);
        // Each coordinate is a 4-term dot product of values up to ~10 m: f32 rounding is a few
        // ulp of 10, so 1e-6 relative to the cloud's magnitude, with margin.
        assert_close(&format!("fuse {name}"), seed, &got, &want, 1e-5);
        let valid: Vec<bool> = want.chunks(4).map(|p| p[3] == 1.0).collect();
        assert!(got.chunks(4).zip(&valid).all(|(p, &v)| (p[3] == 1.0) == v));
        // Bounds: exactly the extremes of the points this device computed.
        let mut lo = [f32::INFINITY; 3];
        let mut hi = [f32::NEG_INFINITY; 3];
        for p in got.chunks(4).filter(|p| p[3] != 0.0) {
            for a in 0..3 {
                lo[a] = lo[a].min(p[a]);
                hi[a] = hi[a].max(p[a]);
            }
        }
        let any = valid.iter().any(|&v| v);
        assert_eq!(
            fused.bounds,
            any.then_some([lo, hi]),
            "fuse {name} bounds (seed {seed})"
        );
    }
}

#[test]
fn fusion_matches_the_f64_back_projection() {
    check_fuse(&cpu(), "cpu");
    if let Some(dev) = fallback() {
        check_fuse(&dev, "fallback");
    }
    // Frames chunked under a 2 KiB binding.
    if let Some(dev) = fresh_fallback() {
        dev.gpu().unwrap().set_max_binding(2048);
        check_fuse(&dev, "fallback chunked");
    }
}

/// A depth is valid when finite and positive on every backend (SPEC section 4), the largest
/// finite f32 included: the shaders once cut at 3.0e38 where the native twin did not. The
/// principal pixel of an odd frame at the identity pose keeps such a point finite.
fn check_largest_depths(dev: &Device, name: &str) {
    let depth = vec![f32::MAX, 3.2e38, 1e-30, f32::INFINITY];
    let identity: [[f32; 4]; 4] =
        std::array::from_fn(|i| std::array::from_fn(|j| if i == j { 1.0 } else { 0.0 }));
    let fr = depth_frames(depth, vec![identity; 4], 1, 1);
    let k = Intrinsics::with_fov(1, 1, 90.0);
    let got = dev
        .to_vec(&fuse_dense(dev, &fr, &k).unwrap().points)
        .unwrap();
    let valid: Vec<f32> = got.chunks(4).map(|p| p[3]).collect();
    assert_eq!(valid, [1.0, 1.0, 1.0, 0.0], "fuse {name}: valid depths");
    assert_eq!(got[2], f32::MAX, "fuse {name}: the largest depth's z");
}

#[test]
fn the_largest_finite_depths_are_valid_on_every_backend() {
    check_largest_depths(&cpu(), "cpu");
    if let Some(dev) = fallback() {
        check_largest_depths(&dev, "fallback");
    }
}

/// The first validation episode (layouts in turn, episode indices below `indices` within each)
/// at `w` x `h` with a moved object that `pick` accepts, reduced to that one move.
fn first_move(
    w: u32,
    h: u32,
    indices: usize,
    pick: impl Fn(&Episode, usize) -> bool,
) -> Option<(Episode, usize)> {
    (0..20).find_map(|layout| {
        (0..indices).find_map(|index| {
            let e = Episode::generate(
                Split::Val,
                layout,
                index,
                false,
                Intrinsics::with_fov(w, h, 90.0),
            );
            let k = e.moved.iter().copied().find(|&k| pick(&e, k))?;
            Some(only_move(e, k))
        })
    })
}

/// A validation episode at a small resolution with only its first moved object at least
/// `min_width` wide and 0.2 m tall (so the default 5 cm voxels keep it) left moved.
fn one_move_episode(w: u32, h: u32, min_width: f64) -> (Episode, usize) {
    first_move(w, h, 10, |e, k| {
        let size = e.objects[k].goal.size;
        size[1] >= 0.2 && size[0] >= min_width
    })
    .expect("a validation episode moving a tall object")
}

/// `e` with only object `k` moved: every other object and openable at its goal state.
fn only_move(mut e: Episode, k: usize) -> (Episode, usize) {
    for (i, o) in e.objects.iter_mut().enumerate() {
        if i != k {
            o.start = o.goal.clone();
        }
    }
    let at = e.moved.iter().position(|&m| m == k).expect("k moved");
    e.same_receptacle = vec![e.same_receptacle[at]];
    e.moved = vec![k];
    e.opened.clear();
    (e, k)
}

/// Frame `f` of a stage alone.
fn one_frame(fr: &StageFrames, f: usize) -> StageFrames {
    let px = fr.height * fr.width;
    StageFrames {
        frames: 1,
        depth: fr.depth[f * px..][..px].to_vec(),
        rgb: fr.rgb[f * px * 3..][..px * 3].to_vec(),
        ids: fr.ids[f * px..][..px].to_vec(),
        poses: vec![fr.poses[f]],
        ..*fr
    }
}

fn stages(e: &Episode) -> [StageFrames; 2] {
    [Stage::Walkthrough, Stage::Unshuffle].map(|s| render_stage(e, s, 0.0))
}

#[test]
fn identical_stages_give_no_change() {
    let (e, _) = one_move_episode(64, 48, 0.0);
    let w = render_stage(&e, Stage::Walkthrough, 0.0);
    let mut devs = vec![("cpu", cpu())];
    devs.extend(fallback().map(|d| ("fallback", d)));
    for (name, dev) in devs {
        let fused = fuse_dense(&dev, &w, &e.intrinsics).unwrap();
        for p in [DiffParams::v1(0.05), v2()] {
            let change = difference(&dev, [&fused, &fused], &p).unwrap();
            assert!(
                change.index[0].is_empty() && change.index[1].is_empty(),
                "{name} {:?}: {} / {} changed points between identical stages",
                p.rule,
                change.index[0].len(),
                change.index[1].len()
            );
        }
    }
}

/// Version 2's differencing at 2 cm voxels (components) with a range-dependent margin.
fn v2() -> DiffParams {
    DiffParams {
        voxel: 0.02,
        margin: 0.03,
        rule: Rule::V2,
        margin_per_metre: 0.01,
        ..DiffParams::default()
    }
}

/// An episode with only one flat (under 3 cm) but wide (over 20 cm: a laptop, a newspaper, a
/// plate) high-contrast object moved, and that object.
fn one_flat_move(w: u32, h: u32) -> (Episode, usize) {
    first_move(w, h, 20, |e, k| {
        let room = e.goal_room();
        let o = &room.objects[k];
        let c = room.surface_colour(o.surface);
        let contrast = (0..3)
            .map(|a| (o.colour[a] - c[a]).powi(2))
            .sum::<f32>()
            .sqrt();
        unshuffle::sim::room::is_flat(o.pose.size)
            && o.pose.size[0].min(o.pose.size[2]) > 0.2
            && contrast > 0.3
    })
    .expect("a validation episode moving a wide flat object")
}

/// A flat object that version 1 loses in the table under it: version 2 finds it on both sides
/// by colour (gap > 0: it lies on what the other stage saw), drops the table it revealed
/// (gap < 0), and leaves one component a side, of that object.
#[test]
fn a_moved_flat_object_is_found_by_colour_and_the_revealed_surface_dropped() {
    let (e, k) = one_flat_move(96, 96);
    let id = k as u32 + 1;
    let frames = stages(&e);
    let dev = cpu();
    let fused = frames
        .each_ref()
        .map(|f| fuse_dense(&dev, f, &e.intrinsics).unwrap());
    let v1 = DiffParams::v1(0.02);
    let old = difference(&dev, [&fused[0], &fused[1]], &v1).unwrap();
    let change = difference(&dev, [&fused[0], &fused[1]], &v2()).unwrap();
    for side in 0..2 {
        let of_object = |c: &unshuffle::perception::difference::Change| {
            c.index[side]
                .iter()
                .filter(|&&i| frames[side].ids[i as usize] == id)
                .count()
        };
        assert!(
            of_object(&change) > 20 && of_object(&change) > 3 * of_object(&old),
            "side {side}: v2 finds {} points of {}, v1 {}",
            of_object(&change),
            e.objects[k].name,
            of_object(&old)
        );
        // Colour changes of the object lie on what the other stage saw (gap > 0), by their
        // median: points at its edges may see past it.
        let mut gaps: Vec<f32> = change.index[side]
            .iter()
            .zip(&change.gap[side])
            .filter(|(&i, &g)| frames[side].ids[i as usize] == id && g != SEEN_THROUGH)
            .map(|(_, &g)| g)
            .collect();
        gaps.sort_by(f32::total_cmp);
        assert!(
            !gaps.is_empty() && gaps[gaps.len() / 2] > 0.0,
            "side {side}: object gaps {:?}",
            &gaps[..gaps.len().min(20)]
        );
        let revealed = change.index[side]
            .iter()
            .zip(&change.gap[side])
            .filter(|(&i, &g)| frames[side].ids[i as usize] == 0 && g < 0.0)
            .count();
        assert!(
            revealed > 10,
            "side {side}: only {revealed} revealed surface points ({} goal {:?} start {:?}; {} changed room points)",
            e.objects[k].name,
            e.objects[k].goal.center,
            e.objects[k].start.center,
            change.index[side].iter().filter(|&&i| frames[side].ids[i as usize] == 0).count()
        );
    }
    let s = Settings {
        diff: v2(),
        ..Settings::default()
    };
    let o = observe(&dev, &scene(&e), [&frames[0], &frames[1]], &s).unwrap();
    for side in &o.sides {
        assert_eq!(side.components, 1, "{} components", side.components);
        let of_id = side.ids.iter().filter(|&&i| i == id).count();
        assert!(
            of_id * 2 > side.ids.len(),
            "{of_id} of {} points are the object's",
            side.ids.len()
        );
    }
}

/// The first validation episodes (layouts in turn) whose shuffle changed an openable of each
/// motion (a drawer's slide, a door's swing) that both stages saw, reduced to that change
/// alone: every pickupable at its goal.
fn openness_changes(w: u32, h: u32) -> Vec<(Episode, usize)> {
    let mut found: Vec<(Episode, usize)> = Vec::new();
    for layout in 0..20 {
        for index in 0..10 {
            let mut e = Episode::generate(
                Split::Val,
                layout,
                index,
                false,
                Intrinsics::with_fov(w, h, 90.0),
            );
            let Some(&k) = e.opened.first() else { continue };
            let slides = |e: &Episode, k: usize| {
                let j = e.objects[k].openable.expect("an openable");
                matches!(
                    e.room.openables[j].part.motion,
                    unshuffle::scene::openable::Motion::Slide { .. }
                )
            };
            if found.iter().any(|(f, fk)| slides(f, *fk) == slides(&e, k)) {
                continue;
            }
            for o in e.objects.iter_mut().filter(|o| o.pickupable) {
                o.start = o.goal.clone();
            }
            e.moved.clear();
            e.same_receptacle.clear();
            e.opened = vec![k];
            let frames = stages(&e);
            let counts = frames.each_ref().map(|f| f.pixel_counts(e.objects.len()));
            if counts.iter().all(|c| c[k] >= 200) {
                found.push((e, k));
            }
            if found.len() == 2 {
                return found;
            }
        }
    }
    panic!("no validation episode changes a drawer and a door in view");
}

/// An opened or closed drawer and door are recognised from the frames as openness changes:
/// one action, which the executor's rule takes to that openable, setting its goal openness
/// within RoomR's 0.2; none of its points is left for a moved-object token.
#[test]
fn openness_changes_become_actions_and_leave_no_components() {
    let dev = cpu();
    for (e, k) in openness_changes(96, 96) {
        let frames = stages(&e);
        let o = observe(
            &dev,
            &scene(&e),
            [&frames[0], &frames[1]],
            &Settings::default(),
        )
        .unwrap();
        let what = format!(
            "{} ({}: goal {:?}, start {:?})",
            e.id, e.objects[k].category, e.objects[k].goal.openness, e.objects[k].start.openness
        );
        assert_eq!(o.openness.len(), 1, "{what}: {:?}", o.openness);
        let a = o.openness[0];
        let j = e.room.openable_at(a.at);
        assert_eq!(j, e.objects[k].openable, "{what}: acts on {j:?}");
        let goal = e.objects[k].goal.openness.unwrap();
        assert!(
            (a.openness - goal).abs() <= 0.2,
            "{what}: sets {}",
            a.openness
        );
        let id = k as u32 + 1;
        for side in &o.sides {
            assert!(
                side.ids.iter().all(|&i| i != id),
                "{what}: {} of the openable's points left in components",
                side.ids.iter().filter(|&&i| i == id).count()
            );
        }
    }
}

/// The WGSL of version 2 against its native twin on a whole shuffle: the same changed points
/// (a contraction to FMA may flip a point at a threshold: at most 0.1% differ) with the same
/// gaps (f32, 1e-5 m).
#[test]
fn differencing_v2_on_the_fallback_adapter_matches_native() {
    let Some(gpu) = fallback() else { return };
    let e = Episode::generate(Split::Val, 4, 1, false, Intrinsics::with_fov(40, 32, 90.0));
    let frames = stages(&e);
    let run = |dev: &Device| {
        let fused = frames
            .each_ref()
            .map(|f| fuse_dense(dev, f, &e.intrinsics).unwrap());
        difference(dev, [&fused[0], &fused[1]], &v2()).unwrap()
    };
    let (a, b) = (run(&cpu()), run(&gpu));
    for side in 0..2 {
        let x: std::collections::BTreeMap<u32, f32> = a.index[side]
            .iter()
            .copied()
            .zip(a.gap[side].iter().copied())
            .collect();
        let y: std::collections::BTreeMap<u32, f32> = b.index[side]
            .iter()
            .copied()
            .zip(b.gap[side].iter().copied())
            .collect();
        assert!(x.len() > 20, "side {side}: {} changed points", x.len());
        let differ = x.keys().filter(|k| !y.contains_key(k)).count()
            + y.keys().filter(|k| !x.contains_key(k)).count();
        assert!(
            differ * 1000 <= x.len(),
            "side {side}: {differ} of {} differ",
            x.len()
        );
        for (k, g) in &x {
            if let Some(h) = y.get(k) {
                assert!(
                    (g - h).abs() <= 1e-5 * g.abs().max(1.0),
                    "pixel {k}: gap {g} vs {h}"
                );
            }
        }
    }
}

/// Points of a stage with no point of the other nearby: the neighbour test alone.
fn unexplained(dev: &Device, fused: [&Fused; 2], grid: &Grid) -> [Vec<usize>; 2] {
    let pts = fused.map(|f| -> Vec<[f32; 4]> {
        bytemuck::cast_slice(&dev.to_vec(&f.points).unwrap()).to_vec()
    });
    let bits = [occupancy(grid, &pts[0]), occupancy(grid, &pts[1])];
    [0, 1].map(|s| {
        (0..pts[s].len())
            .filter(|&i| pts[s][i][3] != 0.0 && !near_occupied(grid, &bits[1 - s], &pts[s][i]))
            .collect()
    })
}

#[test]
fn moving_one_object_changes_exactly_its_two_footprints() {
    // A coarse camera: 64 x 48 pixels sample the room sparsely, so surfaces the object now
    // hides from some views are not covered by the other views' points either.
    let (e, k) = one_move_episode(64, 48, 0.2);
    let id = k as u32 + 1;
    let frames = stages(&e);
    let dev = cpu();
    let fused = frames
        .each_ref()
        .map(|f| fuse_dense(&dev, f, &e.intrinsics).unwrap());
    let change = difference(&dev, [&fused[0], &fused[1]], &DiffParams::v1(0.05)).unwrap();
    for side in 0..2 {
        let ids: Vec<u32> = change.index[side]
            .iter()
            .map(|&i| frames[side].ids[i as usize])
            .collect();
        assert!(
            ids.len() > 20,
            "side {side}: only {} changed points",
            ids.len()
        );
        assert!(
            ids.iter().all(|&i| i == id),
            "side {side}: changed points of ids {:?}, only {id} ({}) moved",
            ids.iter()
                .filter(|&&i| i != id)
                .collect::<std::collections::BTreeSet<_>>(),
            e.objects[k].name
        );
    }
    // The surfaces the object now hides: in one frame alone (no other view to cover them), the
    // room points behind the object's new place have no unshuffle point near them; only the
    // free-space condition keeps them out of the change set.
    let f = (0..frames[1].frames)
        .max_by_key(|&f| {
            frames[1].ids[f * 64 * 48..][..64 * 48]
                .iter()
                .filter(|&&i| i == id)
                .count()
        })
        .unwrap();
    let single = frames.each_ref().map(|fr| one_frame(fr, f));
    let fused1 = single
        .each_ref()
        .map(|fr| fuse_dense(&dev, fr, &e.intrinsics).unwrap());
    let change1 = difference(&dev, [&fused1[0], &fused1[1]], &DiffParams::v1(0.05)).unwrap();
    let hidden = unexplained(&dev, [&fused1[0], &fused1[1]], &change1.grid);
    let background = hidden[0].iter().filter(|&&i| single[0].ids[i] == 0).count();
    assert!(
        background > 10,
        "the object hides only {background} room points"
    );
    for side in 0..2 {
        assert!(
            change1.index[side]
                .iter()
                .all(|&i| single[side].ids[i as usize] == id),
            "side {side}: room points changed in the single frame"
        );
    }
    // One component a side.
    let v1 = Settings {
        diff: DiffParams::v1(0.05),
        split_chroma: 0.0,
        ..Settings::default()
    };
    let o = observe(&dev, &scene(&e), [&frames[0], &frames[1]], &v1).unwrap();
    assert_eq!([o.sides[0].components, o.sides[1].components], [1, 1]);
}

#[test]
fn differencing_on_the_fallback_adapter_matches_native() {
    let Some(gpu) = fallback() else { return };
    let (e, _) = one_move_episode(48, 40, 0.0);
    // A full shuffle this time: several objects moved, two of them at least 5 cm in every
    // direction (flat ones are invisible to version 1's differencing).
    let e = (0..50)
        .map(|i| Episode::generate(Split::Val, e.layout, i, false, e.intrinsics))
        .find(|e| {
            let bulky = |k: &&usize| e.objects[**k].goal.size.iter().all(|&v| v >= 0.05);
            e.moved.len() >= 3 && e.moved.iter().filter(bulky).count() >= 2
        })
        .expect("an episode of that layout moving two bulky objects");
    let frames = stages(&e);
    let p = DiffParams::v1(0.03);
    let run = |dev: &Device| {
        let fused = frames
            .each_ref()
            .map(|f| fuse_dense(dev, f, &e.intrinsics).unwrap());
        difference(dev, [&fused[0], &fused[1]], &p).unwrap()
    };
    let (a, b) = (run(&cpu()), run(&gpu));
    assert_eq!(a.grid, b.grid);
    for side in 0..2 {
        // The same f32 operations on both sides; a contraction to FMA by the shader compiler
        // could move a point across a voxel face, so a few differing points are allowed.
        let (x, y): (
            std::collections::BTreeSet<u32>,
            std::collections::BTreeSet<u32>,
        ) = (
            a.index[side].iter().copied().collect(),
            b.index[side].iter().copied().collect(),
        );
        let differ = x.symmetric_difference(&y).count();
        assert!(x.len() > 20, "side {side}: {} changed points", x.len());
        assert!(
            differ * 1000 <= x.len(),
            "side {side}: {differ} of {} changed points differ between cpu and fallback",
            x.len()
        );
    }
}

/// The episode's frames rendered with 2 cm / 2 degree pose noise: registered poses are
/// much nearer the true ones than the recorded ones are (measured at 112 x 112: 2.46 deg and
/// 3.1 cm off on average before, 0.15 deg and 7.0 mm after, 0.10 deg and 4.1 mm with the
/// common motion that no registration can know removed), and on clean poses registration
/// moves nothing by more than a few millimetres or a tenth of a degree.
#[test]
fn registration_removes_most_of_the_pose_noise() {
    let intr = Intrinsics::with_fov(112, 112, 90.0);
    let mut e = Episode::generate(Split::Val, 3, 0, false, intr);
    let truth: Vec<[[f32; 4]; 4]> = trajectory(&e.goal_room(), MAX_FRAMES)
        .iter()
        .map(|c| c.matrix())
        .collect();
    let mean = |errs: &[(f64, f64)]| {
        let n = errs.len() as f64;
        (
            errs.iter().map(|e| e.0).sum::<f64>() / n,
            errs.iter().map(|e| e.1).sum::<f64>() / n,
        )
    };
    let errors = |poses: &[[[f32; 4]; 4]]| -> Vec<(f64, f64)> {
        poses
            .iter()
            .zip(&truth)
            .map(|(p, t)| pose_error(p, t))
            .collect()
    };
    // Clean: nothing to correct.
    let clean = [Stage::Walkthrough, Stage::Unshuffle].map(|s| render_stage(&e, s, 0.0));
    let [w, u] = register([&clean[0], &clean[1]], &e.intrinsics);
    let (deg, m) = mean(&[errors(&w), errors(&u)].concat());
    // What moved between the stages and the frames that see one wall leave a little:
    // measured 0.06 degrees and 1.9 mm on average at 112 x 112 pixels.
    assert!(
        deg < 0.1 && m < 0.003,
        "clean poses moved by {deg} deg, {m} m"
    );
    // Noisy.
    e.observation.pose_noise = "0.02,2,2".parse().unwrap();
    let noisy = [Stage::Walkthrough, Stage::Unshuffle].map(|s| render_stage(&e, s, 0.0));
    let before = mean(&[errors(&noisy[0].poses), errors(&noisy[1].poses)].concat());
    let [w, u] = register([&noisy[0], &noisy[1]], &e.intrinsics);
    let after = mean(&[errors(&w), errors(&u)].concat());
    // Relative to each other (the common motion, which no registration can know, removed).
    let both = [w, u].concat();
    let truth2 = [truth.clone(), truth.clone()].concat();
    let relative = mean(
        &common_motion_removed(&both, &truth2)
            .iter()
            .zip(&truth2)
            .map(|(p, t)| pose_error(p, t))
            .collect::<Vec<_>>(),
    );
    assert!(
        after.0 < 0.1 * before.0 && after.1 < 0.4 * before.1,
        "recorded {before:?} (deg, m) from the truth, registered {after:?}"
    );
    assert!(
        relative.0 < 0.06 * before.0 && relative.1 < 0.2 * before.1,
        "recorded {before:?} (deg, m) from the truth, registered and moved onto it {relative:?}"
    );
}
