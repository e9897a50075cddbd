//! `unshuffle bench register`: camera pose registration (`perception::register`) on whole
//! validation episodes (both stages, 64 frames each, 224 x 224) at clean poses and at pose
//! noise of 1 cm / 1 degree and 2 cm / 2 degrees: seconds an episode (median) and how far
//! the poses are from the true ones before and after (mean over frames).

use super::{median as median_of, table};
use crate::error::Result;
use crate::perception::denoise::median_depth;
use crate::perception::register::{common_motion_removed, pose_error, register};
use crate::scene::camera::Intrinsics;
use crate::scene::frames::Stage;
use crate::sim::episode::{Episode, PoseNoise, Split, MAX_FRAMES};
use crate::sim::explore::trajectory;
use crate::sim::frames::render_stage;
use crate::Device;
use std::time::Instant;

#[derive(Clone, Debug, serde::Serialize)]
pub struct Report {
    pub episodes: usize,
    pub depth_noise: f64,
    /// The radius of the median taken of the noisy depth first (0: none).
    pub median: usize,
    pub threads: usize,
    pub rows: Vec<Row>,
}

#[derive(Clone, Debug, serde::Serialize)]
pub struct Row {
    /// Position (m, each axis), yaw and horizon (degrees) standard deviations.
    pub pose_noise: [f64; 3],
    pub seconds_per_episode: f64,
    /// Mean rotation error (degrees) and centre distance (m) of the recorded poses, then of
    /// the registered ones, then of the registered ones moved as one body onto the truth
    /// (`relative`: what differencing sees, for whom the whole room's place does not matter).
    pub before: (f64, f64),
    pub after: (f64, f64),
    pub relative: (f64, f64),
}

/// Registers both stages of `episodes` validation episodes (layouts in turn) at each pose
/// noise, their depth with Gaussian noise of `depth_noise` metres and, with `median` over 0,
/// the median of each window of that radius taken first (`perception::denoise`, not timed).
pub fn run(episodes: usize, depth_noise: f64, median: usize) -> Result<Report> {
    let intr = Intrinsics::with_fov(224, 224, 90.0);
    let noises = [[0.0, 0.0, 0.0], [0.01, 1.0, 1.0], [0.02, 2.0, 2.0]];
    let rows = noises
        .iter()
        .map(|&[position, yaw, horizon]| {
            let (mut seconds, mut before, mut after, mut relative) =
                (Vec::new(), Vec::new(), Vec::new(), Vec::new());
            for i in 0..episodes.max(1) {
                let mut e = Episode::generate(Split::Val, i % Split::Val.layouts(), 0, false, intr);
                e.observation.pose_noise = PoseNoise {
                    position,
                    yaw,
                    horizon,
                };
                let truth: Vec<_> = trajectory(&e.goal_room(), MAX_FRAMES)
                    .iter()
                    .map(|c| c.matrix())
                    .collect();
                let mut frames = [Stage::Walkthrough, Stage::Unshuffle]
                    .map(|s| render_stage(&e, s, depth_noise));
                if median > 0 {
                    for f in &mut frames {
                        *f = median_depth(&Device::cpu(), f, median)?;
                    }
                }
                let t = Instant::now();
                let registered = register([&frames[0], &frames[1]], &intr);
                seconds.push(t.elapsed().as_secs_f64());
                let both = [frames[0].poses.clone(), frames[1].poses.clone()].concat();
                let registered = registered.concat();
                let truth = [truth.clone(), truth].concat();
                let aligned = common_motion_removed(&registered, &truth);
                for f in 0..truth.len() {
                    before.push(pose_error(&both[f], &truth[f]));
                    after.push(pose_error(&registered[f], &truth[f]));
                    relative.push(pose_error(&aligned[f], &truth[f]));
                }
            }
            let mean = |e: &[(f64, f64)]| {
                let n = e.len().max(1) as f64;
                (
                    e.iter().map(|x| x.0).sum::<f64>() / n,
                    e.iter().map(|x| x.1).sum::<f64>() / n,
                )
            };
            Ok(Row {
                pose_noise: [position, yaw, horizon],
                seconds_per_episode: median_of(&mut seconds),
                before: mean(&before),
                after: mean(&after),
                relative: mean(&relative),
            })
        })
        .collect::<Result<_>>()?;
    Ok(Report {
        episodes: episodes.max(1),
        depth_noise,
        median,
        threads: rayon::current_num_threads(),
        rows,
    })
}

impl Report {
    pub fn to_table(&self) -> String {
        let rows: Vec<Vec<String>> = self
            .rows
            .iter()
            .map(|r| {
                let [p, y, h] = r.pose_noise;
                vec![
                    format!("{:.0} cm / {y} deg / {h} deg", p * 100.0),
                    format!("{:.3}", r.seconds_per_episode),
                    format!("{:.2} deg, {:.1} mm", r.before.0, r.before.1 * 1e3),
                    format!("{:.2} deg, {:.1} mm", r.after.0, r.after.1 * 1e3),
                    format!("{:.2} deg, {:.1} mm", r.relative.0, r.relative.1 * 1e3),
                ]
            })
            .collect();
        format!(
            "registration of both stages (2 x 64 frames, 224 x 224, depth noise {} m, median radius {}), {} episodes, {} threads\n{}",
            self.depth_noise,
            self.median,
            self.episodes,
            self.threads,
            table(
                &[
                    "pose noise",
                    "s / episode",
                    "recorded",
                    "registered",
                    "registered, common motion removed",
                ],
                &rows
            )
        )
    }
}
