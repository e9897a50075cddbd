//! Rule v3's median of noisy depth (`perception::denoise`): the WGSL kernel and the native twin
//! against a reference that sorts every window, bit for bit (a median is one of its inputs);
//! and what it is for (noise divided, a step kept).

use crate::common::*;
use rand::Rng;
use unshuffle::perception::denoise::{median_depth, residual_noise, MAX_RADIUS};
use unshuffle::scene::frames::StageFrames;
use unshuffle::Device;

fn frames_of(depth: Vec<f32>, f: usize, h: usize, w: usize) -> StageFrames {
    depth_frames(depth, vec![[[0.0; 4]; 4]; f], h, w)
}

/// The reference: each valid depth's window gathered and fully sorted.
fn reference(fr: &StageFrames, r: usize) -> Vec<f32> {
    let (h, w) = (fr.height as isize, fr.width as isize);
    let ok = |d: f32| d.is_finite() && d > 0.0;
    (0..fr.depth.len())
        .map(|i| {
            let d = fr.depth[i];
            if !ok(d) {
                return d;
            }
            let hw = (h * w) as usize;
            let (base, p) = (i / hw * hw, (i % hw) as isize);
            let (v, u) = (p / w, p % w);
            let mut window = vec![];
            for y in v - r as isize..=v + r as isize {
                for x in u - r as isize..=u + r as isize {
                    if (0..h).contains(&y) && (0..w).contains(&x) {
                        let q = fr.depth[base + (y * w + x) as usize];
                        if ok(q) {
                            window.push(q);
                        }
                    }
                }
            }
            window.sort_by(f32::total_cmp);
            window[(window.len() - 1) / 2]
        })
        .collect()
}

fn same_bits(a: &[f32], b: &[f32]) -> Option<usize> {
    assert_eq!(a.len(), b.len(), "lengths");
    (0..a.len()).find(|&i| a[i].to_bits() != b[i].to_bits() && !(a[i].is_nan() && b[i].is_nan()))
}

/// Random frames whose sizes are not multiples of the 256-pixel workgroup, with every kind of
/// invalid depth and repeated values, at every radius; outputs poisoned.
fn check(dev: &Device, name: &str) {
    let (mut rng, seed) = rng(name);
    for r in 0..=MAX_RADIUS {
        let (f, h, w) = (
            rng.random_range(1..4),
            rng.random_range(1..19),
            rng.random_range(1..23),
        );
        let depth = (0..f * h * w)
            .map(|_| match rng.random_range(0..20) {
                0 => 0.0,
                1 => f32::NAN,
                2 => f32::INFINITY,
                3 => -1.0,
                // Ties: a few exact values repeat.
                4 | 5 => [1.5, 2.0][rng.random_range(0..2)],
                _ => rng.random_range(0.1..6.0),
            })
            .collect();
        let fr = frames_of(depth, f, h, w);
        let want = reference(&fr, r);
        let got = median_depth(dev, &fr, r).unwrap().depth;
        if let Some(i) = same_bits(&got, &want) {
            panic!(
                "{name} (seed {seed}), radius {r}, {f} x {h} x {w}: pixel {i} is {} against {}",
                got[i], want[i]
            );
        }
    }
    let fr = frames_of(vec![1.0; 4], 1, 2, 2);
    let Err(err) = median_depth(dev, &fr, MAX_RADIUS + 1) else {
        panic!("{name}: radius {} accepted", MAX_RADIUS + 1)
    };
    assert!(err.to_string().contains("radius 4"), "{err}");
}

#[test]
fn median_native_matches_the_reference_bit_for_bit() {
    check(&cpu(), "median native");
}

#[test]
fn median_on_the_fallback_adapter_matches_the_reference_bit_for_bit() {
    let Some(dev) = fallback() else { return };
    check(&dev, "median wgsl");
}

/// A frame of two planes, a step of 10 cm between them along a column, with Gaussian noise of
/// 5 cm: away from the step the median leaves the noise `residual_noise` says (within 20%: the
/// asymptotic efficiency at 25 samples, and 1/sqrt(2 n) of sampling error over n pixels); at
/// the step, fewer than 1 pixel in 200 a column or more from it is nearer the other plane (the
/// step is 2 noise deviations, so a mean over the window would smear it).
#[test]
fn the_median_divides_plane_noise_and_keeps_a_step() {
    let (mut rng, seed) = rng("median step");
    let (h, w, sigma, r) = (96, 96, 0.05f32, 2);
    let truth: Vec<f32> = (0..h * w)
        .map(|i| if i % w < w / 2 { 2.0 } else { 2.1 })
        .collect();
    let noise = normal(&mut rng, h * w, sigma);
    let depth = truth.iter().zip(&noise).map(|(t, n)| t + n).collect();
    let out = median_depth(&cpu(), &frames_of(depth, 1, h, w), r)
        .unwrap()
        .depth;
    let (mut sq, mut n) = (0.0f64, 0usize);
    for v in r..h - r {
        for u in (r..w - r).filter(|&u| u.abs_diff(w / 2) > r + 1) {
            let e = (out[v * w + u] - truth[v * w + u]) as f64;
            sq += e * e;
            n += 1;
        }
    }
    let rms = (sq / n as f64).sqrt();
    let want = residual_noise(sigma, r) as f64;
    assert!(
        (rms / want - 1.0).abs() < 0.2,
        "seed {seed}: rms {rms:.4} m against the {want:.4} m of the median's efficiency"
    );
    // Which plane a pixel a column or more from the step says it is on.
    let wrong = (0..h)
        .flat_map(|v| (0..w).map(move |u| (v, u)))
        .filter(|&(_, u)| u + 1 < w / 2 || u > w / 2)
        .filter(|&(v, u)| (out[v * w + u] - truth[v * w + u]).abs() > 0.05)
        .count();
    assert!(
        wrong * 200 < h * w,
        "seed {seed}: {wrong} pixels off their plane by more than half the step"
    );
}
