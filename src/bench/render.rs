//! The renderer's rate: rays per second over whole exploration trajectories (both stages) of
//! validation episodes, on the host's threads.

use crate::scene::camera::Intrinsics;
use crate::scene::frames::Stage;
use crate::sim::episode::{Episode, Split};
use crate::sim::explore::trajectory;
use crate::sim::frames::MAX_FRAMES;
use crate::sim::render::{render, stage_scene};

#[derive(Clone, Debug, serde::Serialize)]
pub struct Report {
    pub episodes: usize,
    pub resolution: u32,
    pub frames: usize,
    pub rays: usize,
    pub seconds: f64,
    pub threads: usize,
}

impl Report {
    pub fn rays_per_s(&self) -> f64 {
        self.rays as f64 / self.seconds
    }

    pub fn to_table(&self) -> String {
        format!(
            "{} rays in {:.2} s: {:.1} M rays/s on {} threads ({r}x{r}, {} episodes x 2 stages, {} frames)",
            self.rays,
            self.seconds,
            self.rays_per_s() / 1e6,
            self.threads,
            self.episodes,
            self.frames,
            r = self.resolution
        )
    }
}

/// Renders both stages of `episodes` validation episodes (layouts in turn) at
/// `resolution`², timing the rendering alone.
pub fn run(episodes: usize, resolution: u32) -> Report {
    let intr = Intrinsics::with_fov(resolution, resolution, 90.0);
    let (mut rays, mut frames, mut seconds) = (0usize, 0usize, 0.0);
    for i in 0..episodes {
        let e = Episode::generate(Split::Val, i % Split::Val.layouts(), 0, false, intr);
        let cams = trajectory(&e.goal_room(), MAX_FRAMES);
        for stage in [Stage::Walkthrough, Stage::Unshuffle] {
            let scene = stage_scene(&e, stage);
            let t = std::time::Instant::now();
            for cam in &cams {
                std::hint::black_box(render(&scene, &intr, cam));
            }
            seconds += t.elapsed().as_secs_f64();
            frames += cams.len();
            rays += cams.len() * (resolution * resolution) as usize;
        }
    }
    Report {
        episodes,
        resolution,
        frames,
        rays,
        seconds,
        threads: rayon::current_num_threads(),
    }
}
