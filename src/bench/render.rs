//! The renderer's rate: rays per second over whole exploration trajectories (both stages) of
//! validation episodes, on the host's threads, by each traversal in the same run: one ray at
//! a time through the hierarchy (the renderer before tiles) and a tile of rays at a time,
//! alternating frame by frame so a busy machine slows both alike. The frames of the two are
//! compared pixel by pixel.

use crate::scene::camera::Intrinsics;
use crate::scene::frames::Stage;
use crate::sim::episode::{Episode, Split};
use crate::sim::explore::trajectory;
use crate::sim::frames::MAX_FRAMES;
use crate::sim::render::{render_with, stage_scene, Traversal};

#[derive(Clone, Debug, serde::Serialize)]
pub struct Report {
    pub episodes: usize,
    pub resolution: u32,
    pub frames: usize,
    pub rays: usize,
    /// Seconds one ray at a time and by tiles.
    pub one_ray_seconds: f64,
    pub tiles_seconds: f64,
    /// Pixels whose depth, colour or id differ between the two.
    pub pixels_differing: usize,
    pub threads: usize,
}

impl Report {
    pub fn rays_per_s(&self, seconds: f64) -> f64 {
        self.rays as f64 / seconds
    }

    pub fn to_table(&self) -> String {
        format!(
            "{} rays ({r}x{r}, {} episodes x 2 stages, {} frames) on {} threads:\n  one ray at a \
             time: {:.1} M rays/s\n  tiles of {t}x{t}: {:.1} M rays/s ({:.2}x)\n  pixels \
             differing: {}",
            self.rays,
            self.episodes,
            self.frames,
            self.threads,
            self.rays_per_s(self.one_ray_seconds) / 1e6,
            self.rays_per_s(self.tiles_seconds) / 1e6,
            self.one_ray_seconds / self.tiles_seconds,
            self.pixels_differing,
            r = self.resolution,
            t = crate::sim::render::TILE,
        )
    }
}

/// Renders both stages of `episodes` validation episodes (layouts in turn) at
/// `resolution`², each frame by both traversals, timing the rendering alone.
pub fn run(episodes: usize, resolution: u32) -> Report {
    let intr = Intrinsics::with_fov(resolution, resolution, 90.0);
    let (mut rays, mut frames, mut seconds, mut differing) = (0usize, 0usize, [0.0; 2], 0usize);
    for i in 0..episodes {
        let e = Episode::generate(Split::Val, i % Split::Val.layouts(), 0, false, intr);
        let cams = trajectory(&e.goal_room(), MAX_FRAMES);
        for stage in [Stage::Walkthrough, Stage::Unshuffle] {
            let scene = stage_scene(&e, stage);
            for cam in &cams {
                let mut timed = |k: usize, how| {
                    let t = std::time::Instant::now();
                    let f = render_with(&scene, &intr, cam, how);
                    seconds[k] += t.elapsed().as_secs_f64();
                    f
                };
                let (a, b) = (timed(0, Traversal::OneRay), timed(1, Traversal::Tiles));
                differing += (0..a.ids.len())
                    .filter(|&p| {
                        a.depth[p].to_bits() != b.depth[p].to_bits()
                            || a.ids[p] != b.ids[p]
                            || a.rgb[p * 3..p * 3 + 3] != b.rgb[p * 3..p * 3 + 3]
                    })
                    .count();
            }
            frames += cams.len();
            rays += cams.len() * (resolution * resolution) as usize;
        }
    }
    Report {
        episodes,
        resolution,
        frames,
        rays,
        one_ray_seconds: seconds[0],
        tiles_seconds: seconds[1],
        pixels_differing: differing,
        threads: rayon::current_num_threads(),
    }
}
