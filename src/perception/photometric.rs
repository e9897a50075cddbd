//! Photometric changes between the two stages (`Settings::photometric`): a real camera's
//! exposure and white balance change between two walks, and its colours are noisy. Version 2
//! differencing compares colours at the same place to within 0.02 a channel, so a 0.8x darker
//! unshuffle stage turned every surface into change. Here the places both stages agree on
//! geometrically (a sample of the unshuffle stage's pixels, moved into the walkthrough's
//! nearest frame, whose depth there agrees within the differencing margin) give
//!
//! - a gain per channel (the median of goal / shuffled over those places, dark and saturated
//!   values left out): the unshuffle stage's colours are corrected by it before fusion, so
//!   components and their colour features compare across the stages; and
//! - the colour threshold: the colour distance that `QUANTILE` of those places stay within
//!   after the correction, when it is above the settings' (what colour noise leaves).
//!
//! Moved objects are a few percent of a room's surface, so medians and the quantile are the
//! room's, not theirs. With too few agreeing places the settings' threshold and gain 1 stand.

use super::difference::DiffParams;
use super::fuse::{camera_point, cameras, nearest_views, valid_depth, NO_FRAME};
use crate::scene::camera::Intrinsics;
use crate::scene::frames::StageFrames;
use rayon::prelude::*;

/// Pixels sampled a frame, on a grid.
const SAMPLES_PER_FRAME: usize = 1024;
/// Channel values at or below this (too dark to tell a gain) or at or above `BRIGHT`
/// (saturated) are left out of the gain.
const DARK: u8 = 12;
const BRIGHT: u8 = 250;
/// The share of agreeing places whose corrected colour distance the threshold covers.
const QUANTILE: f64 = 0.95;
/// Fewest agreeing places for an estimate.
const MIN_PAIRS: usize = 500;

/// What the two stages' colours say of each other.
#[derive(Clone, Copy, Debug, PartialEq)]
pub struct Photometric {
    /// The unshuffle stage's colours times this are the walkthrough's (r, g, b).
    pub gain: [f32; 3],
    /// The colour threshold for differencing (rgb distance, 0..1 a channel).
    pub colour: f32,
    /// The agreeing places it was estimated from.
    pub pairs: usize,
}

/// Colours (walkthrough, unshuffle) of places both stages saw at the same depth.
fn agreeing(
    frames: [&StageFrames; 2],
    poses: [&[[[f32; 4]; 4]]; 2],
    intr: &Intrinsics,
    d: &DiffParams,
) -> Vec<([u8; 3], [u8; 3])> {
    let (w, h) = (frames[1].width, frames[1].height);
    let nearest = nearest_views(&cameras(poses[1]), &cameras(poses[0]));
    let stride = (((w * h) as f64 / SAMPLES_PER_FRAME as f64).sqrt() as usize).max(1);
    let (fx, fy, cx, cy) = (
        intr.fx as f32,
        intr.fy as f32,
        intr.cx as f32,
        intr.cy as f32,
    );
    (0..frames[1].frames)
        .into_par_iter()
        .filter(|&f| nearest[f] != NO_FRAME)
        .flat_map_iter(|f| {
            let (g, to) = (nearest[f] as usize, &poses[0][nearest[f] as usize]);
            let from = &poses[1][f];
            let mut out = Vec::new();
            for v in (stride / 2..h).step_by(stride) {
                for u in (stride / 2..w).step_by(stride) {
                    let i = f * w * h + v * w + u;
                    let z = frames[1].depth[i];
                    if !valid_depth(z) {
                        continue;
                    }
                    let c = camera_point(u, v, z, &[fx, fy, cx, cy]);
                    let x: [f32; 3] = std::array::from_fn(|r| {
                        (0..3).map(|k| from[r][k] * c[k]).sum::<f32>() + from[r][3]
                    });
                    // Into the walkthrough's frame: R^T (x - t).
                    let q: [f32; 3] = std::array::from_fn(|k| {
                        (0..3).map(|r| to[r][k] * (x[r] - to[r][3])).sum::<f32>()
                    });
                    if q[2] < 0.1 {
                        continue;
                    }
                    let (pu, pv) = (q[0] / q[2] * fx + cx, cy - q[1] / q[2] * fy);
                    if !(pu >= 0.0 && pv >= 0.0 && pu < w as f32 && pv < h as f32) {
                        continue;
                    }
                    let j = g * w * h + pv as usize * w + pu as usize;
                    let dz = frames[0].depth[j];
                    let margin = d.base_margin() + d.margin_per_metre * q[2];
                    if valid_depth(dz) && (dz - q[2]).abs() <= margin {
                        let rgb =
                            |s: usize, k: usize| std::array::from_fn(|a| frames[s].rgb[k * 3 + a]);
                        out.push((rgb(0, j), rgb(1, i)));
                    }
                }
            }
            out
        })
        .collect()
}

/// The median of `v` (`None` when empty), reordering it.
fn median(v: &mut [f32]) -> Option<f32> {
    if v.is_empty() {
        return None;
    }
    let mid = v.len() / 2;
    let (_, m, _) = v.select_nth_unstable_by(mid, f32::total_cmp);
    Some(*m)
}

/// The gain and colour threshold of two stages' frames (`poses` as perception uses them).
pub fn estimate(
    frames: [&StageFrames; 2],
    poses: [&[[[f32; 4]; 4]]; 2],
    intr: &Intrinsics,
    d: &DiffParams,
) -> Photometric {
    let pairs = agreeing(frames, poses, intr, d);
    let none = Photometric {
        gain: [1.0; 3],
        colour: d.colour,
        pairs: pairs.len(),
    };
    if pairs.len() < MIN_PAIRS {
        return none;
    }
    let usable = |v: u8| v > DARK && v < BRIGHT;
    let gain: [f32; 3] = std::array::from_fn(|c| {
        let mut ratios: Vec<f32> = pairs
            .iter()
            .filter(|(g, s)| usable(g[c]) && usable(s[c]))
            .map(|(g, s)| g[c] as f32 / s[c] as f32)
            .collect();
        if ratios.len() < MIN_PAIRS {
            return 1.0;
        }
        median(&mut ratios).unwrap_or(1.0)
    });
    let mut distances: Vec<f32> = pairs
        .iter()
        .map(|(g, s)| {
            let d2: f32 = (0..3)
                .map(|c| {
                    let corrected = (s[c] as f32 * gain[c]).round().clamp(0.0, 255.0);
                    ((g[c] as f32 - corrected) / 255.0).powi(2)
                })
                .sum();
            d2.sqrt()
        })
        .collect();
    let k = ((distances.len() as f64 * QUANTILE) as usize).min(distances.len() - 1);
    let (_, q, _) = distances.select_nth_unstable_by(k, f32::total_cmp);
    Photometric {
        gain,
        colour: d.colour.max(*q),
        ..none
    }
}

/// `frames` with every colour times `gain` (rounded, clamped to 0..255).
pub fn corrected(frames: &StageFrames, gain: [f32; 3]) -> StageFrames {
    let mut out = frames.clone();
    out.rgb.par_chunks_mut(3).for_each(|px| {
        for (v, g) in px.iter_mut().zip(gain) {
            *v = (*v as f32 * g).round().clamp(0.0, 255.0) as u8;
        }
    });
    out
}
