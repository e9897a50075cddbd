//! A focused volume (`tsdf::allocate` with a focus): only the blocks that reading some pixels
//! back can touch, and, per frame, the tiles of pixels whose rays can reach them, so
//! allocation walks those rays only.

use crate::perception::fuse::{dot4, floor, ray, valid_depth};
use crate::scene::frames::StageFrames;
use rayon::prelude::*;

/// The blocks a focused volume keeps, as a bitmap over their bounding box (a lookup for each
/// of the millions of ray samples allocation takes).
pub(super) struct Wanted {
    blocks: Vec<[i32; 3]>,
    lo: [i32; 3],
    size: [usize; 3],
    bits: Vec<bool>,
}

/// Pixels a side of the tiles whose rays [`Wanted::tiles`] culls.
pub(super) const TILE: usize = 8;

/// A frame's camera and the volume's block edge, as [`Wanted::tiles`] projects blocks.
pub(super) struct Camera {
    pub k: [f32; 4],
    pub w: usize,
    pub h: usize,
    /// A block's edge, metres.
    pub edge: f32,
}

impl Wanted {
    pub(super) fn new(blocks: Vec<[i32; 3]>) -> Self {
        let lo: [i32; 3] = std::array::from_fn(|a| blocks.iter().map(|b| b[a]).min().unwrap_or(0));
        let size: [usize; 3] = std::array::from_fn(|a| {
            blocks
                .iter()
                .map(|b| (b[a] - lo[a]) as usize + 1)
                .max()
                .unwrap_or(0)
        });
        let mut wanted = Wanted {
            blocks: Vec::new(),
            lo,
            size,
            bits: vec![false; size.iter().product()],
        };
        for &b in &blocks {
            let i = wanted.index(b).expect("inside its own box");
            wanted.bits[i] = true;
        }
        wanted.blocks = blocks;
        wanted
    }

    /// Which tiles of a `w` x `h` frame (camera-from-world rows `rows`) hold a pixel whose
    /// ray can pass through a wanted block at a depth of at least `near`: each block cut at
    /// that depth and its corners projected, their bounding box a pixel wider (every point of
    /// a convex block projects inside its corners' hull).
    pub(super) fn tiles(&self, rows: &[[f32; 4]], cam: &Camera, near: f32) -> Vec<bool> {
        let (k, w, h) = (cam.k, cam.w, cam.h);
        let (tw, th) = (w.div_ceil(TILE), h.div_ceil(TILE));
        let mut tiles = vec![false; tw * th];
        let edge = cam.edge;
        let near = near.max(1e-3);
        for b in &self.blocks {
            let corner: [[f32; 3]; 8] = std::array::from_fn(|c| {
                let x = [
                    (b[0] + (c as i32 & 1)) as f32 * edge,
                    (b[1] + (c as i32 >> 1 & 1)) as f32 * edge,
                    (b[2] + (c as i32 >> 2)) as f32 * edge,
                    1.0,
                ];
                [dot4(&rows[0], &x), dot4(&rows[1], &x), dot4(&rows[2], &x)]
            });
            let (mut lo, mut hi) = ([f32::MAX; 2], [f32::MIN; 2]);
            let mut take = |p: [f32; 3]| {
                let uv = [k[0] * p[0] / p[2] + k[2], k[3] - k[1] * p[1] / p[2]];
                for a in 0..2 {
                    lo[a] = lo[a].min(uv[a]);
                    hi[a] = hi[a].max(uv[a]);
                }
            };
            for (c, p) in corner.iter().enumerate() {
                if p[2] >= near {
                    take(*p);
                }
                // Where an edge to a corner with a higher bit crosses the cut.
                for bit in [1, 2, 4] {
                    let q = corner[c | bit];
                    if c & bit == 0 && (p[2] >= near) != (q[2] >= near) {
                        let t = (near - p[2]) / (q[2] - p[2]);
                        take(std::array::from_fn(|a| p[a] + t * (q[a] - p[a])));
                    }
                }
            }
            if lo[0] > hi[0] {
                continue; // wholly nearer than any sample
            }
            let range = |lo: f32, hi: f32, n: usize| {
                let first = ((lo - 1.0).clamp(0.0, n as f32 * TILE as f32) as usize / TILE).min(n);
                let last =
                    ((hi + 1.0).clamp(0.0, n as f32 * TILE as f32) as usize / TILE + 1).min(n);
                first..last.max(first)
            };
            for ty in range(lo[1], hi[1], th) {
                for tx in range(lo[0], hi[0], tw) {
                    tiles[ty * tw + tx] = true;
                }
            }
        }
        tiles
    }

    fn index(&self, b: [i32; 3]) -> Option<usize> {
        let mut i = 0;
        for a in (0..3).rev() {
            let r = b[a].wrapping_sub(self.lo[a]) as u32 as usize;
            if r >= self.size[a] {
                return None;
            }
            i = i * self.size[a] + r;
        }
        Some(i)
    }

    pub(super) fn holds(&self, b: [i32; 3]) -> bool {
        self.index(b).is_some_and(|i| self.bits[i])
    }
}

/// The sorted blocks within 2 voxels of the rays of the `focus` pixels, `reach` either side
/// of their depths, walked in steps of at most a voxel: a sample on the ray is within half a
/// voxel of a step, and its trilinear voxels within 1.5 voxels of it.
pub(super) fn wanted_blocks(
    frames: &StageFrames,
    poses: &[[[f32; 4]; 4]],
    k: &[f32; 4],
    voxel: f32,
    reach: f32,
    focus: &[u32],
) -> Vec<[i32; 3]> {
    let (h, w) = (frames.height, frames.width);
    let inv = 1.0 / voxel;
    let mut wanted: Vec<[i32; 3]> = focus
        .par_chunks(4096)
        .flat_map_iter(|chunk| {
            let mut marked = Vec::new();
            for &p in chunk {
                let p = p as usize;
                let d = frames.depth.get(p).copied().unwrap_or(0.0);
                if !valid_depth(d) {
                    continue;
                }
                let (f, i) = (p / (h * w), p % (h * w));
                let (o, r) = ray(&poses[f][..3], i % w, i / w, k);
                let length = (r[0] * r[0] + r[1] * r[1] + r[2] * r[2]).sqrt();
                let (near, far) = ((d - reach).max(0.0), d + reach);
                let steps = ((far - near) * length / voxel).ceil().max(1.0) as usize;
                for s in 0..=steps {
                    let z = near + (far - near) * s as f32 / steps as f32;
                    let x: [f32; 3] = std::array::from_fn(|a| o[a] + r[a] * z);
                    let lo: [i32; 3] = std::array::from_fn(|a| floor(x[a] * inv - 2.0) as i32 >> 3);
                    let hi: [i32; 3] = std::array::from_fn(|a| floor(x[a] * inv + 2.0) as i32 >> 3);
                    for bz in lo[2]..=hi[2] {
                        for by in lo[1]..=hi[1] {
                            for bx in lo[0]..=hi[0] {
                                marked.push([bx, by, bz]);
                            }
                        }
                    }
                }
                // Keep the list from growing with the band's repeats.
                if marked.len() > 1 << 16 {
                    marked.sort_unstable();
                    marked.dedup();
                }
            }
            marked.sort_unstable();
            marked.dedup();
            marked
        })
        .collect();
    wanted.sort_unstable();
    wanted.dedup();
    wanted
}
