//! `unshuffle bench perception`: fusion and voxel differencing in points per second over whole
//! episodes, and batched EM in point-iterations per second for batches of 1, 64 and 1024
//! scenes. Wall-clock times, uploads and readbacks included (what a caller of the API waits).

use super::{median, table};
use crate::backend::Device;
use crate::episodes::scene;
use crate::error::Result;
use crate::perception::denoise::median_depth;
use crate::perception::difference::{difference, DiffParams, Rule};
use crate::perception::fuse::fuse_dense;
use crate::perception::gmm::{fit, EmBatch, EmParams};
use crate::perception::pipeline::{fit_mixtures, observe, Settings};
use crate::perception::raycast::{refuse, render};
use crate::perception::tsdf::{integrate, FusionParams, BLOCK_VOXELS};
use crate::scene::camera::Intrinsics;
use crate::scene::frames::Stage;
use crate::sim::episode::{Episode, Split};
use crate::sim::frames::render_stage;
use std::time::Instant;

#[derive(Clone, Debug, serde::Serialize)]
pub struct Report {
    pub backend: String,
    /// Points of both stages of one episode (224 x 224, 64 frames a stage).
    pub episode_points: usize,
    pub fuse_points_per_s: f64,
    pub difference_points_per_s: f64,
    /// Perception's own stages of an episode whose frames are rendered (fusion, differencing,
    /// components, openness recognition, EM: `observe` and `fit_mixtures` at the default
    /// settings), episodes per second (median).
    pub episodes_per_s: f64,
    /// Rule v3 (`perception::tsdf`) on the same episodes' frames with 2 cm depth noise: voxel
    /// updates (a voxel projected into one of its block's frames) per second of integration,
    /// pixels read back per second, the whole volume's bytes for a stage and the focused
    /// one's that v3 builds (only where its changed pixels read it; medians), and perception's
    /// own stages at that noise with v3, with v3 and pose registration (`--register`: the
    /// frames' poses refined against each other first), and with v2.
    pub tsdf_updates_per_s: f64,
    pub raycast_pixels_per_s: f64,
    pub volume_bytes: f64,
    pub focused_volume_bytes: f64,
    pub v3_episodes_per_s: f64,
    pub v3_registered_episodes_per_s: f64,
    pub v2_noisy_episodes_per_s: f64,
    /// v3's median of noisy depth (`perception::denoise`, the default radius): a stage's
    /// pixels per second; and perception's own stages at 5 cm of depth noise, where v3 takes
    /// it, episodes per second.
    pub median_pixels_per_s: f64,
    pub v3_median_episodes_per_s: f64,
    pub em: Vec<EmRow>,
}

#[derive(Clone, Debug, serde::Serialize)]
pub struct EmRow {
    pub scenes: usize,
    pub points: usize,
    pub mean_iterations: f64,
    pub seconds: f64,
    /// Sum over scenes of iterations x points, per second.
    pub point_iterations_per_s: f64,
}

/// Scenes of three components of 300 points each (an episode side's changed objects, here
/// close enough to overlap), seeded one-hot from their true components with a fifth of the
/// labels wrong, so EM iterates.
fn em_scenes(scenes: usize) -> (Vec<[f32; 3]>, Vec<usize>, Vec<u32>) {
    let (mut points, mut offsets, mut labels) = (Vec::new(), vec![0], Vec::new());
    let mut draw = crate::rng::Draw::new(7, 9);
    for _ in 0..scenes {
        for c in 0..3u32 {
            let centre = [
                draw.range(2.0, 2.4),
                draw.range(0.8, 1.0),
                draw.range(2.0, 2.4),
            ];
            for _ in 0..300 {
                points.push(std::array::from_fn(|a| {
                    (centre[a] + draw.range(-0.08, 0.08) + draw.range(-0.08, 0.08)) as f32
                }));
                labels.push(if draw.index(5) == 0 {
                    draw.index(3) as u32
                } else {
                    c
                });
            }
        }
        offsets.push(points.len());
    }
    (points, offsets, labels)
}

pub fn run(dev: &Device, episodes: usize, em_batches: &[usize]) -> Result<Report> {
    let intr = Intrinsics::with_fov(224, 224, 90.0);
    let (mut fuse_s, mut diff_s, mut episode_s, mut points) =
        (Vec::new(), Vec::new(), Vec::new(), 0);
    let (mut updates, mut raycast, mut bytes, mut v3_s, mut v2_s) =
        (Vec::new(), Vec::new(), Vec::new(), Vec::new(), Vec::new());
    let mut v3_registered_s = Vec::new();
    let (mut median_px, mut v3_median_s) = (Vec::new(), Vec::new());
    let mut focused = Vec::new();
    for i in 0..episodes.max(1) {
        let e = Episode::generate(Split::Val, i % Split::Val.layouts(), 0, false, intr);
        let frames = [Stage::Walkthrough, Stage::Unshuffle].map(|s| render_stage(&e, s, 0.0));
        dev.synchronize();
        let t = Instant::now();
        let a = fuse_dense(dev, &frames[0], &intr)?;
        let b = fuse_dense(dev, &frames[1], &intr)?;
        dev.synchronize();
        fuse_s.push(t.elapsed().as_secs_f64());
        let t = Instant::now();
        difference(dev, [&a, &b], &DiffParams::default())?;
        diff_s.push(t.elapsed().as_secs_f64());
        points = a.points.rows() + b.points.rows();
        let s = Settings::default();
        let t = Instant::now();
        let o = observe(dev, &scene(&e), [&frames[0], &frames[1]], &s)?;
        fit_mixtures(dev, &[o], &s.em)?;
        episode_s.push(t.elapsed().as_secs_f64());

        const NOISE: f32 = 0.02;
        let noisy =
            [Stage::Walkthrough, Stage::Unshuffle].map(|s| render_stage(&e, s, NOISE as f64));
        let f = FusionParams::default();
        dev.synchronize();
        let t = Instant::now();
        let v = integrate(
            dev,
            &noisy[0],
            &noisy[0].poses,
            &intr,
            f.voxel,
            f.truncation_at(NOISE),
            None,
        )?;
        dev.synchronize();
        updates
            .push(v.layout.frames.len() as f64 * BLOCK_VOXELS as f64 / t.elapsed().as_secs_f64());
        bytes.push(v.bytes() as f64);
        let t = Instant::now();
        render(dev, &v, &noisy[0], &noisy[0].poses, &intr, false, None)?;
        raycast.push(noisy[0].depth.len() as f64 / t.elapsed().as_secs_f64());
        // The focused volume: v2's changed pixels of the walkthrough at this noise.
        let change = {
            let diff = DiffParams {
                depth_noise: NOISE,
                ..DiffParams::default()
            };
            let a = fuse_dense(dev, &noisy[0], &intr)?;
            let b = fuse_dense(dev, &noisy[1], &intr)?;
            difference(dev, [&a, &b], &diff)?
        };
        let (_, stats) = refuse(
            dev,
            &noisy[0],
            &noisy[0].poses,
            &intr,
            &f,
            NOISE,
            Some(&change.index[0]),
        )?;
        focused.push(stats.bytes as f64);
        dev.synchronize();
        let t = Instant::now();
        median_depth(dev, &noisy[0], FusionParams::default().median)?;
        median_px.push(noisy[0].depth.len() as f64 / t.elapsed().as_secs_f64());
        const MEDIAN_NOISE: f32 = 0.05;
        let very = [Stage::Walkthrough, Stage::Unshuffle]
            .map(|s| render_stage(&e, s, MEDIAN_NOISE as f64));
        let mut s = Settings::default();
        s.diff.depth_noise = MEDIAN_NOISE;
        let t = Instant::now();
        let o = observe(dev, &scene(&e), [&very[0], &very[1]], &s)?;
        fit_mixtures(dev, &[o], &s.em)?;
        v3_median_s.push(t.elapsed().as_secs_f64());
        for (rule, register, times) in [
            (Rule::V3, false, &mut v3_s),
            (Rule::V3, true, &mut v3_registered_s),
            (Rule::V2, false, &mut v2_s),
        ] {
            let mut s = Settings::default();
            s.diff.rule = rule;
            s.register = register;
            s.diff.depth_noise = NOISE;
            let t = Instant::now();
            let o = observe(dev, &scene(&e), [&noisy[0], &noisy[1]], &s)?;
            fit_mixtures(dev, &[o], &s.em)?;
            times.push(t.elapsed().as_secs_f64());
        }
    }
    let mut em = Vec::new();
    for &scenes in em_batches {
        let (pts, offsets, labels) = em_scenes(scenes);
        let batch = EmBatch {
            points: &pts,
            offsets: &offsets,
            labels: &labels,
            k: 3,
        };
        let t = Instant::now();
        let m = fit(dev, &batch, &EmParams::default())?;
        let seconds = t.elapsed().as_secs_f64();
        let work: f64 = (0..scenes)
            .map(|s| m.iterations[s] as f64 * (offsets[s + 1] - offsets[s]) as f64)
            .sum();
        em.push(EmRow {
            scenes,
            points: pts.len(),
            mean_iterations: m.iterations.iter().map(|&i| i as f64).sum::<f64>() / scenes as f64,
            seconds,
            point_iterations_per_s: work / seconds,
        });
    }
    Ok(Report {
        backend: dev.describe(),
        episode_points: points,
        fuse_points_per_s: points as f64 / median(&mut fuse_s),
        difference_points_per_s: points as f64 / median(&mut diff_s),
        episodes_per_s: 1.0 / median(&mut episode_s),
        tsdf_updates_per_s: median(&mut updates),
        raycast_pixels_per_s: median(&mut raycast),
        volume_bytes: median(&mut bytes),
        focused_volume_bytes: median(&mut focused),
        v3_episodes_per_s: 1.0 / median(&mut v3_s),
        v3_registered_episodes_per_s: 1.0 / median(&mut v3_registered_s),
        v2_noisy_episodes_per_s: 1.0 / median(&mut v2_s),
        median_pixels_per_s: median(&mut median_px),
        v3_median_episodes_per_s: 1.0 / median(&mut v3_median_s),
        em,
    })
}

impl Report {
    pub fn to_table(&self) -> String {
        let mut out = format!(
            "{}: an episode's {} points (2 stages x 64 frames x 224^2): fusion {:.1} M points/s, differencing {:.1} M points/s; perception's own stages {:.2} episodes/s\n",
            self.backend,
            self.episode_points,
            self.fuse_points_per_s / 1e6,
            self.difference_points_per_s / 1e6,
            self.episodes_per_s
        );
        out.push_str(&format!(
            "rule v3 at 2 cm depth noise: integration {:.1} M voxel updates/s, read-back {:.2} M pixels/s, a stage's volume {:.1} MB (focused, as v3 builds it: {:.1} MB); perception's own stages {:.2} episodes/s, registered {:.2} (v2 on the same frames {:.2})\n",
            self.tsdf_updates_per_s / 1e6,
            self.raycast_pixels_per_s / 1e6,
            self.volume_bytes / 1e6,
            self.focused_volume_bytes / 1e6,
            self.v3_episodes_per_s,
            self.v3_registered_episodes_per_s,
            self.v2_noisy_episodes_per_s
        ));
        out.push_str(&format!(
            "rule v3 at 5 cm depth noise: the median of noisy depth {:.2} M pixels/s; perception's own stages {:.2} episodes/s\n",
            self.median_pixels_per_s / 1e6,
            self.v3_median_episodes_per_s
        ));
        let rows: Vec<Vec<String>> = self
            .em
            .iter()
            .map(|r| {
                vec![
                    r.scenes.to_string(),
                    r.points.to_string(),
                    format!("{:.1}", r.mean_iterations),
                    format!("{:.3}", r.seconds),
                    format!("{:.1}", r.point_iterations_per_s / 1e6),
                ]
            })
            .collect();
        out.push_str(&table(
            &[
                "EM scenes",
                "points",
                "iterations",
                "seconds",
                "M point-iterations/s",
            ],
            &rows,
        ));
        out
    }
}
