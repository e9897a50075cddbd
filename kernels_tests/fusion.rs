//! Perception v3's fusion (`perception::tsdf`, `perception::raycast`): the volume and its
//! read-back against analytic surfaces, the WGSL kernels on the software adapter against the
//! native twins, and what fusion is for (depth noise averaged away).

use crate::common::*;
use rand::{Rng, SeedableRng};
use unshuffle::perception::difference::Rule;
use unshuffle::perception::pipeline::{observe, Settings};
use unshuffle::perception::raycast::{refuse, render, FUSED_ERROR_PER_VOXEL};
use unshuffle::perception::tsdf::{integrate, FusionParams, Volume, BLOCK_VOXELS};
use unshuffle::scene::camera::Intrinsics;
use unshuffle::scene::frames::{Stage, StageFrames};
use unshuffle::sim::episode::{Episode, Split};
use unshuffle::sim::frames::render_stage;
use unshuffle::Device;

/// Frames of a wall at z = `wall` (world), seen straight on by cameras at z = 0 looking down
/// +z from random places in x and y: depth = wall everywhere, colour a gradient.
fn wall_frames(
    rng: &mut rand::rngs::StdRng,
    f: usize,
    w: usize,
    h: usize,
    wall: f32,
) -> StageFrames {
    let poses: Vec<[[f32; 4]; 4]> = (0..f)
        .map(|_| {
            let (x, y) = (rng.random_range(-0.3..0.3), rng.random_range(-0.3..0.3));
            [
                [1.0, 0.0, 0.0, x],
                [0.0, 1.0, 0.0, y],
                [0.0, 0.0, 1.0, 0.0],
                [0.0, 0.0, 0.0, 1.0],
            ]
        })
        .collect();
    let rgb = (0..f * w * h)
        .flat_map(|i| [(i % w * 255 / w) as u8, 128, ((i / w) % h * 255 / h) as u8])
        .collect();
    StageFrames {
        frames: f,
        height: h,
        width: w,
        depth: vec![wall; f * w * h],
        rgb,
        ids: vec![0; f * w * h],
        poses,
    }
}

/// Host copies of a volume's voxels: (distance, weight) pairs and colours.
fn voxels(dev: &Device, v: &Volume) -> (Vec<f32>, Vec<u32>) {
    (dev.to_vec(&v.tsdf).unwrap(), dev.to_vec(&v.rgb).unwrap())
}

/// A wall seen straight on has projective distance equal to the true distance: every voxel
/// with weight holds min(wall - z, truncation) and every pixel reads the wall's depth back.
#[test]
fn a_wall_seen_straight_on_fuses_to_its_distance_and_reads_back_exactly() {
    let (mut rng, seed) = rng("fusion wall");
    let (w, h, wall) = (29, 21, 2.0f32);
    let k = Intrinsics::with_fov(w as u32, h as u32, 70.0);
    let fr = wall_frames(&mut rng, 5, w, h, wall);
    let (voxel, truncation) = (0.02, 0.06);
    let v = integrate(&cpu(), &fr, &fr.poses, &k, voxel, truncation, None).unwrap();
    let (tsdf, _) = voxels(&cpu(), &v);
    let mut weighted = 0;
    for (b, block) in v.layout.blocks.iter().enumerate() {
        for l in 0..BLOCK_VOXELS {
            let (s, weight) = (
                tsdf[2 * (b * BLOCK_VOXELS + l)],
                tsdf[2 * (b * BLOCK_VOXELS + l) + 1],
            );
            if weight == 0.0 {
                continue;
            }
            weighted += 1;
            let z = ((block[2] * 8 + (l as i32 >> 6)) as f32 + 0.5) * voxel;
            let want = (wall - z).min(truncation);
            // Each frame's term is d - z in f32 (a few ulp of 2 m), averaged: 1e-6 m.
            assert!(
                (s - want).abs() < 1e-5 && want >= -truncation,
                "voxel at z {z}: distance {s}, want {want} (seed {seed})"
            );
        }
    }
    assert!(
        weighted > 1000,
        "{weighted} voxels with weight (seed {seed})"
    );
    let (depth, _) = render(&cpu(), &v, &fr, &fr.poses, &k, false, None).unwrap();
    for (i, d) in depth.iter().enumerate() {
        let (u, v) = (i % w, i / w % h);
        if *d == 0.0 {
            // Only at a frame's border may a voxel of the stencil lie outside every view.
            assert!(
                u == 0 || v == 0 || u == w - 1 || v == h - 1,
                "pixel ({u}, {v}) of frame {} found no surface (seed {seed})",
                i / (w * h)
            );
            continue;
        }
        // Trilinear interpolation of a linear field is exact; the crossing is found to rounding.
        assert!(
            (d - wall).abs() < 1e-4,
            "depth {d} read back at ({u}, {v}), wall at {wall} (seed {seed})"
        );
    }
}

/// Sizes that are not multiples of the block or the workgroup; depth with holes and noise.
fn noisy_episode_frames(w: u32, h: u32, frames: usize, noise: f64) -> (Episode, StageFrames) {
    let mut e = Episode::generate(Split::Val, 3, 1, false, Intrinsics::with_fov(w, h, 90.0));
    e.observation.frames_per_stage = frames;
    let mut fr = render_stage(&e, Stage::Walkthrough, noise);
    // A few holes, as real depth cameras leave.
    for (i, d) in fr.depth.iter_mut().enumerate() {
        if i % 97 == 3 {
            *d = 0.0;
        } else if i % 101 == 7 {
            *d = f32::NAN;
        }
    }
    (e, fr)
}

/// Integration on `dev` against the native twin, and the read-back on `reader` (`None`: only
/// integration).
fn check_kernels(dev: &Device, reader: Option<&Device>, name: &str) {
    let (e, fr) = noisy_episode_frames(37, 23, 6, 0.01);
    let k = &e.intrinsics;
    let (voxel, truncation) = (0.03, 0.09);
    let native = integrate(&cpu(), &fr, &fr.poses, k, voxel, truncation, None).unwrap();
    let gpu = integrate(dev, &fr, &fr.poses, k, voxel, truncation, None).unwrap();
    assert_eq!(native.layout, gpu.layout, "{name}: the host allocates both");
    let (t0, c0) = voxels(&cpu(), &native);
    let (t1, c1) = voxels(dev, &gpu);
    assert_eq!(t0.len(), t1.len());
    for i in 0..t0.len() / 2 {
        // A voxel's terms are projected depths of a few metres, summed over at most 6 frames
        // in the same order: f32 rounding of the projection (a few ulp of 5 m) and of the sums.
        let (s0, w0, s1, w1) = (t0[2 * i], t0[2 * i + 1], t1[2 * i], t1[2 * i + 1]);
        let same_terms = (w0 - w1).abs() <= 1e-4 * w0.abs().max(1e-6);
        assert!(
            same_terms && (s0 - s1).abs() <= 1e-4,
            "{name}: voxel {i}: native ({s0}, {w0}), kernel ({s1}, {w1})"
        );
        // Colours are means of the same terms, rounded to 8 bits: at most a level apart.
        let ch = |c: u32, s: u32| ((c >> s) & 255) as i32;
        for s in [0, 8, 16] {
            assert!(
                (ch(c0[i], s) - ch(c1[i], s)).abs() <= 1,
                "{name}: voxel {i}: colour {:06x} vs {:06x}",
                c0[i],
                c1[i]
            );
        }
    }
    let Some(dev) = reader else {
        return;
    };
    // The read-back from one volume (the native one, uploaded), so only the kernel differs.
    let shared = Volume {
        layout: native.layout.clone(),
        tsdf: dev.upload(&t0, &[t0.len() / 2, 2]).unwrap(),
        rgb: dev.upload(&c0, &[c0.len()]).unwrap(),
        voxel,
        truncation,
    };
    // All pixels, then a list of them in random order with repeats (the kernel's index path).
    let mut rng = rand::rngs::StdRng::seed_from_u64(5);
    let n = fr.depth.len() as u32;
    let listed: Vec<u32> = (0..n / 3).map(|_| rng.random_range(0..n)).collect();
    for (colour, pixels) in [(false, None), (true, None), (true, Some(&listed[..]))] {
        let (d0, r0) = render(&cpu(), &native, &fr, &fr.poses, k, colour, pixels).unwrap();
        let (d1, r1) = render(dev, &shared, &fr, &fr.poses, k, colour, pixels).unwrap();
        let mut disagree = 0;
        for i in 0..d0.len() {
            if (d0[i] > 0.0) != (d1[i] > 0.0) {
                disagree += 1;
                continue;
            }
            // The crossing of a trilinear field refined once: both find the same bracket but
            // for samples within rounding of zero; 0.1 mm covers a different bracket's secant.
            assert!(
                (d0[i] - d1[i]).abs() <= 1e-4,
                "{name}: pixel {i}: depth {} vs {}",
                d0[i],
                d1[i]
            );
            let ch = |c: u32, s: u32| ((c >> s) & 255) as i32;
            for s in [0, 8, 16] {
                assert!(
                    (ch(r0[i], s) - ch(r1[i], s)).abs() <= 1,
                    "{name}: pixel {i}: colour {:x} vs {:x}",
                    r0[i],
                    r1[i]
                );
            }
        }
        // A sign decided on a sample within rounding of zero may end one search and not the
        // other: allowed at a few pixels in ten thousand.
        assert!(
            disagree * 2000 <= d0.len(),
            "{name}: {disagree} of {} pixels found the surface on one backend only",
            d0.len()
        );
    }
}

#[test]
fn fusion_on_the_fallback_adapter_matches_native() {
    if let Some(dev) = fallback() {
        check_kernels(&dev, Some(&dev), "fallback");
    }
    // Blocks chunked under a 64 KiB binding (16 blocks a dispatch); the read-back binds the
    // whole volume, so it cannot run under such a limit.
    if let Some(dev) = fresh_fallback() {
        dev.gpu().unwrap().set_max_binding(1 << 16);
        check_kernels(&dev, None, "fallback chunked");
    }
}

/// A volume built only for some pixels (`focus`: a patch of every frame, as v3 asks for its
/// changed pixels) holds fewer blocks, and those pixels read back exactly what the whole
/// volume gives them, on the native backend and through the kernels.
#[test]
fn a_focused_volume_reads_its_pixels_back_as_the_whole_volume_does() {
    let (e, fr) = noisy_episode_frames(40, 30, 8, 0.02);
    let k = &e.intrinsics;
    let (voxel, truncation) = (0.02, 0.1);
    let hw = (fr.height * fr.width) as u32;
    // A 9 x 7 patch a frame, somewhere else in each.
    let mut rng = rand::rngs::StdRng::seed_from_u64(11);
    let mut focus = Vec::new();
    for f in 0..fr.frames as u32 {
        let (u0, v0) = (rng.random_range(0..31u32), rng.random_range(0..23u32));
        for v in v0..v0 + 7 {
            for u in u0..u0 + 9 {
                focus.push(f * hw + v * fr.width as u32 + u);
            }
        }
    }
    let whole = integrate(&cpu(), &fr, &fr.poses, k, voxel, truncation, None).unwrap();
    let (all, _) = render(&cpu(), &whole, &fr, &fr.poses, k, true, None).unwrap();
    let mut devices = vec![("native", cpu())];
    devices.extend(fallback().map(|d| ("fallback", d)));
    for (name, dev) in &devices {
        let part = integrate(dev, &fr, &fr.poses, k, voxel, truncation, Some(&focus)).unwrap();
        assert!(
            part.layout.blocks.len() < whole.layout.blocks.len(),
            "{name}: {} of {} blocks",
            part.layout.blocks.len(),
            whole.layout.blocks.len()
        );
        let (got, _) = render(dev, &part, &fr, &fr.poses, k, true, Some(&focus)).unwrap();
        let crossed = got.iter().filter(|&&d| d > 0.0).count();
        assert!(
            crossed * 10 > focus.len() * 9,
            "{name}: {crossed} of {} read back",
            focus.len()
        );
        for (j, &p) in focus.iter().enumerate() {
            let want = all[p as usize];
            // Native: the same blocks, frames and sums, bit for bit; the kernels: as
            // `fusion_on_the_fallback_adapter_matches_native` allows (0.1 mm).
            let tol = if *name == "native" { 0.0 } else { 1e-4 };
            assert!(
                (got[j] > 0.0) == (want > 0.0) && (got[j] - want).abs() <= tol,
                "{name}: pixel {p}: focused {} against whole {want}",
                got[j]
            );
        }
        eprintln!(
            "{name}: focused volume {} blocks of {}, {crossed} of {} pixels read back",
            part.layout.blocks.len(),
            whole.layout.blocks.len(),
            focus.len()
        );
    }
}

/// RMS of `got - want` over the pixels where both hold a depth, and that count.
fn rms_off(got: &[f32], want: &[f32]) -> (f64, usize) {
    let (mut sq, mut n) = (0.0f64, 0usize);
    for (&g, &w) in got.iter().zip(want) {
        if g > 0.0 && w > 0.0 {
            sq += ((g - w) as f64).powi(2);
            n += 1;
        }
    }
    ((sq / n.max(1) as f64).sqrt(), n)
}

/// What fusion is for: a stage's 64 views of its surfaces averaged, the depth read back from
/// the volume is much closer to the true depth than any one noisy frame; what `refuse` gives
/// differencing blends the two by their noise, and leaves exact depth alone.
#[test]
fn fusion_averages_depth_noise_away() {
    let (e, clean) = noisy_episode_frames(96, 72, 64, 0.0);
    let k = &e.intrinsics;
    let p = FusionParams {
        voxel: 0.02,
        ..FusionParams::default()
    };
    let (same, stats) = refuse(&cpu(), &clean, &clean.poses, k, &p, 0.0, None).unwrap();
    let bits = |f: &StageFrames| f.depth.iter().map(|d| d.to_bits()).collect::<Vec<u32>>();
    assert!(
        bits(&same) == bits(&clean) && same.rgb == clean.rgb && stats.noise == 0.0,
        "exact depth is kept as it is"
    );
    for sigma in [0.0f32, 0.02] {
        let mut noisy = render_stage(&e, Stage::Walkthrough, sigma as f64);
        // The same holes as the clean frames.
        for (n, &c) in noisy.depth.iter_mut().zip(&clean.depth) {
            if c.is_nan() || c <= 0.0 {
                *n = c;
            }
        }
        let v = integrate(
            &cpu(),
            &noisy,
            &noisy.poses,
            k,
            p.voxel,
            p.truncation_at(sigma),
            None,
        )
        .unwrap();
        let (fused, _) = render(&cpu(), &v, &noisy, &noisy.poses, k, false, None).unwrap();
        let (rms, n) = rms_off(&fused, &clean.depth);
        let (raw, valid) = rms_off(&noisy.depth, &clean.depth);
        let lost = 1.0 - n as f64 / valid as f64;
        eprintln!(
            "depth noise {sigma} m: raw {:.2} mm, volume {:.2} mm rms off the clean depth; {:.2}% \
             of pixels found no surface; {} blocks, {:.1} MB",
            raw * 1e3,
            rms * 1e3,
            lost * 100.0,
            v.layout.blocks.len(),
            v.bytes() as f64 / 1e6
        );
        assert!(
            lost < 0.02,
            "{:.2}% of the pixels found no surface",
            lost * 100.0
        );
        // Without noise the volume's own error (corners and thin objects rounded off), which
        // `FUSED_ERROR_PER_VOXEL` states; with noise well under half of it.
        let bound = if sigma == 0.0 {
            1.2 * (FUSED_ERROR_PER_VOXEL * p.voxel) as f64
        } else {
            0.5 * sigma as f64
        };
        assert!(
            rms < bound,
            "volume depth {rms} m rms off the clean depth at noise {sigma}"
        );
        if sigma > 0.0 {
            let (refused, stats) =
                refuse(&cpu(), &noisy, &noisy.poses, k, &p, sigma, None).unwrap();
            let (blended, _) = rms_off(&refused.depth, &clean.depth);
            eprintln!(
                "  refused: {:.2} mm rms, noise left stated {:.2} mm",
                blended * 1e3,
                stats.noise * 1e3
            );
            assert!(blended < rms && (stats.noise as f64) < 0.5 * sigma as f64);
        }
    }
}

/// Rule v3 finds what version 2 finds (the same changed points; in this room its
/// revealed-surface and view rules change no component either, so the same components and
/// object ids) and only moves those points onto the fused surfaces; on exact depth it is
/// version 2.
#[test]
fn rule_v3_keeps_version_2s_changes_and_moves_their_points_only() {
    let mut e = Episode::generate(Split::Val, 3, 1, false, Intrinsics::with_fov(64, 48, 90.0));
    e.observation.frames_per_stage = 32;
    let sc = unshuffle::episodes::scene(&e);
    for sigma in [0.0f32, 0.02] {
        let frames =
            [Stage::Walkthrough, Stage::Unshuffle].map(|s| render_stage(&e, s, sigma as f64));
        let mut s2 = Settings::default();
        s2.diff.rule = Rule::V2;
        s2.diff.depth_noise = sigma;
        let mut s3 = s2;
        s3.diff.rule = Rule::V3;
        let v2 = observe(&cpu(), &sc, [&frames[0], &frames[1]], &s2).unwrap();
        let v3 = observe(&cpu(), &sc, [&frames[0], &frames[1]], &s3).unwrap();
        if sigma == 0.0 {
            assert_eq!(v2, v3, "on exact depth v3 is v2");
            continue;
        }
        let mut moved = 0;
        for (a, b) in v2.sides.iter().zip(&v3.sides) {
            assert_eq!(
                (&a.label, &a.ids, a.components),
                (&b.label, &b.ids, b.components)
            );
            assert!(a.xyz.len() > 20, "{} changed points", a.xyz.len());
            moved += a.xyz.iter().zip(&b.xyz).filter(|(p, q)| p != q).count();
            // Points move along their rays by at most the truncation distance.
            let t = s3.fusion.truncation_at(sigma);
            for (p, q) in a.xyz.iter().zip(&b.xyz) {
                let d = (0..3).map(|k| (p[k] - q[k]).powi(2)).sum::<f32>().sqrt();
                assert!(d <= 1.8 * t, "a point moved {d} m");
            }
        }
        assert!(moved > 0, "no point was placed on a fused surface");
        assert_eq!(v2.openness, v3.openness);
        // With fused colour the same points take the volume's colours (averaged over views).
        let mut s3c = s3;
        s3c.fusion.colour = true;
        let v3c = observe(&cpu(), &sc, [&frames[0], &frames[1]], &s3c).unwrap();
        assert!(v3c.sides.iter().zip(&v3.sides).any(|(a, b)| a.rgb != b.rgb));
    }
}

/// One frame whose recorded pose is 8 degrees off (6 pixels at this resolution) (what registration leaves of a frame that
/// sees one wall): version 2 finds changes all over what it sees; v3 drops the components that
/// frame makes alone (seen in fewer than `min_views` frames) and keeps the room's own.
#[test]
fn a_component_one_badly_posed_frame_makes_is_noise_under_v3() {
    let mut e = Episode::generate(Split::Val, 3, 1, false, Intrinsics::with_fov(64, 48, 90.0));
    e.observation.frames_per_stage = 32;
    let sc = unshuffle::episodes::scene(&e);
    let clean = [Stage::Walkthrough, Stage::Unshuffle].map(|s| render_stage(&e, s, 0.0));
    let mut turned = clean[1].clone();
    let (c, s) = (8.0f32.to_radians().cos(), 8.0f32.to_radians().sin());
    let m = turned.poses[10];
    // The pose times a turn about the camera's own vertical axis.
    for r in 0..3 {
        let (x, z) = (m[r][0], m[r][2]);
        turned.poses[10][r][0] = c * x - s * z;
        turned.poses[10][r][2] = s * x + c * z;
    }
    let mut s2 = Settings::default();
    s2.diff.rule = Rule::V2;
    let mut s3 = s2;
    s3.diff.rule = Rule::V3;
    let count = |st: &Settings, unshuffle: &StageFrames| {
        let o = observe(&cpu(), &sc, [&clean[0], unshuffle], st).unwrap();
        o.sides.map(|s| s.components)
    };
    let (v2_clean, v2_turned) = (count(&s2, &clean[1]), count(&s2, &turned));
    let (v3_clean, v3_turned) = (count(&s3, &clean[1]), count(&s3, &turned));
    assert_eq!(
        v3_clean, v2_clean,
        "clean frames: every component is seen in several frames"
    );
    assert!(
        v2_turned[0] + v2_turned[1] > v2_clean[0] + v2_clean[1],
        "v2 finds no change the turned frame makes: {v2_turned:?} against {v2_clean:?}"
    );
    assert_eq!(
        v3_turned, v3_clean,
        "v3 keeps a component the turned frame made"
    );
}
