//! Perception v3's fusion: each stage's frames averaged into a sparse truncated signed-distance
//! volume (`shaders/tsdf.wgsl`, its native twin here); `perception::raycast` reads every
//! pixel's depth back from it. The 64 noisy views of a surface become one averaged surface,
//! on which v3 places the points version 2's rule found changed.
//!
//! The host allocates the volume: every valid pixel marks the blocks of 8 x 8 x 8 voxels its
//! ray crosses within the truncation distance (plus a voxel) of its depth; the blocks, sorted,
//! get an open-addressing table (keys of 10 bits an axis, relative to the smallest block) and,
//! per block, the ascending list of frames that marked it. Integration runs a voxel an
//! invocation over its block's frames, so the order of the weighted sums never depends on
//! scheduling. v3 asks for a focused volume: only the blocks its changed pixels read back
//! (`perception::focus`), a tenth or less of a stage's.

use super::focus::{wanted_blocks, Camera, Wanted, TILE};
use crate::backend::tensor::Tensor;
use crate::backend::{device_range, device_rows, Device};
use crate::error::{shape_err, Error, Result};
use crate::gpu::{Access, GpuContext, Kernel};
use crate::perception::fuse::{
    camera_point, check_posed, dot4, floor, kernel_intrinsics, pack_rgb, pose_rows, ray,
    unpack_rgb, valid_depth,
};
use crate::scene::camera::Intrinsics;
use crate::scene::frames::StageFrames;
use crate::shaders;
use rayon::prelude::*;

static INTEGRATE: Kernel = Kernel {
    shader: &shaders::TSDF,
    entry: "integrate",
    bindings: &[
        Access::Read,
        Access::Read,
        Access::Read,
        Access::Read,
        Access::Read,
        Access::Read,
        Access::ReadWrite,
        Access::ReadWrite,
    ],
};
/// Voxels along a block's edge, and in a block.
pub const BLOCK: i32 = 8;
pub const BLOCK_VOXELS: usize = 512;
/// Bits of a block coordinate in a table key (1024 blocks an axis: 164 m at 2 cm voxels).
const KEY_BITS: i32 = 10;
const EMPTY: u32 = u32::MAX;
const MIN_COS: f32 = 0.1;
/// Depths beyond this are not fused (the pixel keeps its own): a stray far sample would
/// stretch the volume's key range for nothing.
pub const MAX_RANGE: f32 = 20.0;
/// The most blocks a stage's volume may take (402 MB of voxels): past it the frames are not a
/// surface (noise, a unit error) and fusion stops with an error instead of exhausting memory.
pub const MAX_BLOCKS: usize = 1 << 16;

/// What fusion is asked for, and rule v3's other settings (absent from v2's records).
#[derive(Clone, Copy, Debug, PartialEq, serde::Serialize, serde::Deserialize)]
pub struct FusionParams {
    /// Voxel edge of the volume, metres.
    pub voxel: f32,
    /// Truncation distance without depth noise, metres; three standard deviations of the
    /// stated noise join it.
    pub truncation: f32,
    /// Take each pixel's colour from the volume too (else the frame's own is kept).
    pub colour: bool,
    /// A change component must hold points of at least this many frames of its stage (a
    /// component one badly posed frame makes is seen in that frame alone). Absent from the
    /// records before it: 1, no such test.
    #[serde(default = "one")]
    pub min_views: usize,
    /// Under stated depth noise of at least `median_from`, each frame's depth first becomes the
    /// median of the window of this radius around it, pixels (`perception::denoise`; 0: none).
    /// Absent from the records before it: 0.
    #[serde(default)]
    pub median: usize,
    /// The depth noise (standard deviation, metres) from which the median is taken: below it the
    /// median's rounding of edges and thin parts costs more than the noise it removes.
    #[serde(default = "median_from")]
    pub median_from: f32,
    /// After the median, the change rule's margins take this share of the stated depth noise
    /// (the median's own 0.31 at radius 2 leaves its heavy tails at edges as changes).
    #[serde(default = "half")]
    pub median_noise: f32,
}

fn one() -> usize {
    1
}

fn half() -> f32 {
    0.5
}

fn median_from() -> f32 {
    0.03
}

impl Default for FusionParams {
    fn default() -> Self {
        Self {
            voxel: 0.02,
            truncation: 0.04,
            colour: false,
            min_views: 3,
            median: 2,
            median_from: median_from(),
            median_noise: half(),
        }
    }
}

impl FusionParams {
    /// The truncation distance for frames of depth noise `noise` (standard deviation, metres).
    pub fn truncation_at(&self, noise: f32) -> f32 {
        self.truncation + 3.0 * noise
    }
}

/// Where a stage's volume has blocks, and how to find them.
#[derive(Clone, Debug, PartialEq)]
pub struct Layout {
    /// Block coordinates (voxel coordinates >> 3), ascending.
    pub blocks: Vec<[i32; 3]>,
    /// The smallest block coordinate on each axis; keys are relative to it.
    pub origin: [i32; 3],
    /// (key, block) pairs; `EMPTY` keys are free slots.
    pub table: Vec<u32>,
    /// The frames that marked block b are `frames[offsets[b]..offsets[b + 1]]`, ascending.
    pub offsets: Vec<u32>,
    pub frames: Vec<u32>,
}

impl Layout {
    pub(crate) fn slots(&self) -> usize {
        self.table.len() / 2
    }

    pub(crate) fn shift(&self) -> u32 {
        32 - self.slots().trailing_zeros()
    }

    /// The voxel index of integer voxel coordinates `g`, if its block is allocated.
    #[inline(always)]
    pub(crate) fn voxel_at(&self, g: [i32; 3]) -> Option<usize> {
        let r: [i32; 3] = std::array::from_fn(|a| (g[a] >> 3) - self.origin[a]);
        if r.iter().any(|&r| !(0..1 << KEY_BITS).contains(&r)) {
            return None;
        }
        let key = r[0] as u32 | (r[1] as u32) << 10 | (r[2] as u32) << 20;
        let mask = self.slots() - 1;
        let mut h = (key.wrapping_mul(0x9e37_79b1) >> self.shift()) as usize;
        for _ in 0..=mask {
            match self.table[2 * h] {
                k if k == key => {
                    let l = [g[0] & 7, g[1] & 7, g[2] & 7];
                    return Some(
                        self.table[2 * h + 1] as usize * BLOCK_VOXELS
                            + (l[0] + 8 * l[1] + 64 * l[2]) as usize,
                    );
                }
                EMPTY => return None,
                _ => h = (h + 1) & mask,
            }
        }
        None
    }
}

/// A stage fused into its volume: per voxel (signed distance, weight) and a packed colour.
pub struct Volume {
    pub layout: Layout,
    pub tsdf: Tensor,
    pub rgb: Tensor<u32>,
    pub voxel: f32,
    pub truncation: f32,
}

impl Volume {
    /// Bytes the volume holds on its device (voxels, table and frame lists).
    pub fn bytes(&self) -> usize {
        let l = &self.layout;
        l.blocks.len() * (BLOCK_VOXELS * 12 + 16)
            + (l.table.len() + l.offsets.len() + l.frames.len()) * 4
    }
}

/// Allocates the blocks that `frames` at `poses` see within `truncation` (and a voxel) of
/// their surfaces, with the table and the frames of every block. With `focus` (frame-major
/// pixel indices) only the blocks that reading those pixels back can touch are kept: each
/// focus pixel's ray is walked over the same band in steps of at most a voxel, and every block
/// within 2 voxels of a step is wanted (what a trilinear sample between two steps reads).
/// Kept blocks have the frames they have without a focus, so they integrate to the same values
/// and those pixels read back the same depths.
pub fn allocate(
    frames: &StageFrames,
    poses: &[[[f32; 4]; 4]],
    intr: &Intrinsics,
    voxel: f32,
    truncation: f32,
    focus: Option<&[u32]>,
) -> Result<Layout> {
    let (h, w) = (frames.height, frames.width);
    let k = kernel_intrinsics(intr);
    let inv = 1.0 / voxel;
    let edge = BLOCK as f32 * voxel;
    let reach = truncation + voxel;
    let wanted = focus.map(|focus| {
        let usable = |&&p: &&u32| {
            frames
                .depth
                .get(p as usize)
                .is_some_and(|&d| d <= MAX_RANGE)
        };
        let focus: Vec<u32> = focus.iter().filter(usable).copied().collect();
        Wanted::new(wanted_blocks(frames, poses, &k, voxel, reach, &focus))
    });
    let (_, to_cam) = pose_rows(poses);
    let per_frame: Vec<Vec<[i32; 3]>> = (0..frames.frames)
        .into_par_iter()
        .map(|f| {
            let m = &poses[f][..3];
            let depth = &frames.depth[f * h * w..][..h * w];
            let tiles = wanted.as_ref().map(|wanted| {
                // No ray sample of this frame is nearer than this.
                let nearest = depth
                    .iter()
                    .filter(|&&d| valid_depth(d) && d <= MAX_RANGE)
                    .fold(f32::MAX, |m, &d| m.min(d));
                let cam = Camera { k, w, h, edge };
                wanted.tiles(&to_cam[f * 3..f * 3 + 3], &cam, nearest - reach)
            });
            let mut marked = Vec::new();
            let mut recent = [None; 64];
            for (i, &d) in depth.iter().enumerate() {
                if !valid_depth(d) || d > MAX_RANGE {
                    continue;
                }
                let tile = (i / w / TILE) * w.div_ceil(TILE) + i % w / TILE;
                if tiles.as_ref().is_some_and(|t| !t[tile]) {
                    continue;
                }
                let (o, r) = ray(m, i % w, i / w, &k);
                let (near, far) = ((d - reach).max(0.0), d + reach);
                let steps = ((far - near) / (0.5 * edge)).ceil().max(1.0) as usize;
                for s in 0..=steps {
                    let z = near + (far - near) * s as f32 / steps as f32;
                    let b: [i32; 3] =
                        std::array::from_fn(|a| floor((o[a] + r[a] * z) * inv) as i32 >> 3);
                    if wanted.as_ref().is_some_and(|wanted| !wanted.holds(b)) {
                        continue;
                    }
                    // Neighbouring pixels mark the same blocks: a small cache keeps most
                    // repeats out of the list.
                    let slot = (b[0].wrapping_mul(73) ^ b[1].wrapping_mul(19) ^ b[2]) as usize & 63;
                    if recent[slot] != Some(b) {
                        recent[slot] = Some(b);
                        marked.push(b);
                    }
                }
            }
            marked.sort_unstable();
            marked.dedup();
            marked
        })
        .collect();
    let mut blocks: Vec<[i32; 3]> = per_frame.iter().flatten().copied().collect();
    blocks.sort_unstable();
    blocks.dedup();
    if blocks.len() > MAX_BLOCKS {
        return Err(Error::InvalidConfig(format!(
            "fusion: the frames' surfaces fill {} blocks of {} voxels, over the {MAX_BLOCKS} a \
             stage may take ({:.0} MB); depth this scattered is not a surface (or the voxel of \
             {voxel} m is too fine)",
            blocks.len(),
            BLOCK_VOXELS,
            (MAX_BLOCKS * BLOCK_VOXELS * 12) as f64 / 1e6
        )));
    }
    let origin: [i32; 3] = std::array::from_fn(|a| blocks.iter().map(|b| b[a]).min().unwrap_or(0));
    if let Some(b) = blocks
        .iter()
        .find(|b| (0..3).any(|a| b[a] - origin[a] >= 1 << KEY_BITS))
    {
        return Err(Error::InvalidConfig(format!(
            "fusion: the frames' surfaces span from block {origin:?} to {b:?}, over the {} \
             blocks ({:.0} m at voxel {voxel} m) a volume's key holds on each axis",
            1 << KEY_BITS,
            (1 << KEY_BITS) as f32 * edge
        )));
    }
    let slots = (2 * blocks.len()).next_power_of_two().max(2);
    let mut layout = Layout {
        blocks,
        origin,
        table: vec![EMPTY; 2 * slots],
        offsets: Vec::new(),
        frames: Vec::new(),
    };
    let shift = layout.shift();
    for (i, b) in layout.blocks.iter().enumerate() {
        let r: [u32; 3] = std::array::from_fn(|a| (b[a] - origin[a]) as u32);
        let key = r[0] | r[1] << 10 | r[2] << 20;
        let mut h = (key.wrapping_mul(0x9e37_79b1) >> shift) as usize;
        while layout.table[2 * h] != EMPTY {
            h = (h + 1) & (slots - 1);
        }
        layout.table[2 * h] = key;
        layout.table[2 * h + 1] = i as u32;
    }
    // The frames of each block: counted, then placed in frame order.
    let index = |b: &[i32; 3]| layout.blocks.binary_search(b).expect("allocated");
    let mut counts = vec![0u32; layout.blocks.len() + 1];
    for marked in &per_frame {
        for b in marked {
            counts[index(b) + 1] += 1;
        }
    }
    for i in 1..counts.len() {
        counts[i] += counts[i - 1];
    }
    let mut next = counts.clone();
    let mut list = vec![0u32; *counts.last().unwrap_or(&0) as usize];
    for (f, marked) in per_frame.iter().enumerate() {
        for b in marked {
            let slot = &mut next[index(b)];
            list[*slot as usize] = f as u32;
            *slot += 1;
        }
    }
    layout.offsets = counts;
    layout.frames = list;
    Ok(layout)
}

/// Fuses one stage's frames at `poses` into its volume on `dev` (with `focus`, only where
/// reading those pixels back needs it: [`allocate`]).
pub fn integrate(
    dev: &Device,
    frames: &StageFrames,
    poses: &[[[f32; 4]; 4]],
    intr: &Intrinsics,
    voxel: f32,
    truncation: f32,
    focus: Option<&[u32]>,
) -> Result<Volume> {
    let (h, w) = (frames.height, frames.width);
    check_posed("integrate", frames, poses, intr)?;
    let layout = allocate(frames, poses, intr, voxel, truncation, focus)?;
    let (_, to_cam) = pose_rows(poses);
    if layout.blocks.is_empty() {
        return Ok(Volume {
            layout,
            tsdf: dev.from_vec(Vec::new(), &[0, 2])?,
            rgb: dev.from_vec(Vec::new(), &[0])?,
            voxel,
            truncation,
        });
    }
    let k = kernel_intrinsics(intr);
    let n = layout.blocks.len() * BLOCK_VOXELS;
    let (tsdf, rgb) = match dev {
        Device::Cpu(_) => {
            let rgb_in = pack_rgb(&frames.rgb);
            let samples = pixel_weights(frames, intr);
            let mut tsdf = vec![0.0f32; n * 2];
            let mut rgb = vec![0u32; n];
            tsdf.par_chunks_mut(BLOCK_VOXELS * 2)
                .zip(rgb.par_chunks_mut(BLOCK_VOXELS))
                .enumerate()
                .for_each(|(b, (t, c))| {
                    let list =
                        &layout.frames[layout.offsets[b] as usize..layout.offsets[b + 1] as usize];
                    let block = Block {
                        b: layout.blocks[b],
                        samples: &samples,
                        rgb: &rgb_in,
                        to_cam: &to_cam,
                        k: &k,
                        size: (w, h),
                        voxel,
                        truncation,
                    };
                    block.integrate(list, t, c);
                });
            (dev.from_vec(tsdf, &[n, 2])?, dev.from_vec(rgb, &[n])?)
        }
        Device::Gpu(ctx) => {
            integrate_gpu(dev, ctx, &layout, frames, intr, &to_cam, voxel, truncation)?
        }
    };
    Ok(Volume {
        layout,
        tsdf,
        rgb,
        voxel,
        truncation,
    })
}

/// Integer voxel coordinates of voxel `l` of block `b`.
fn voxel_of(b: [i32; 3], l: usize) -> [i32; 3] {
    let l = l as i32;
    [
        b[0] * BLOCK + (l & 7),
        b[1] * BLOCK + ((l >> 3) & 7),
        b[2] * BLOCK + (l >> 6),
    ]
}

/// cos of the angle between pixel (u, v)'s ray and the surface the depth image shows there.
fn cos_view(depth: &[f32], w: usize, h: usize, u: usize, v: usize, d: f32, k: &[f32; 4]) -> f32 {
    if u == 0 || v == 0 || u + 1 >= w || v + 1 >= h {
        return 1.0;
    }
    let at = |u: usize, v: usize| depth[v * w + u];
    let (l, r, t, b) = (at(u - 1, v), at(u + 1, v), at(u, v - 1), at(u, v + 1));
    if ![l, r, t, b].into_iter().all(valid_depth) {
        return 1.0;
    }
    let sub = |a: [f32; 4], b: [f32; 4]| [a[0] - b[0], a[1] - b[1], a[2] - b[2]];
    let dx = sub(camera_point(u + 1, v, r, k), camera_point(u - 1, v, l, k));
    let dy = sub(camera_point(u, v - 1, t, k), camera_point(u, v + 1, b, k));
    let n = [
        dx[1] * dy[2] - dx[2] * dy[1],
        dx[2] * dy[0] - dx[0] * dy[2],
        dx[0] * dy[1] - dx[1] * dy[0],
    ];
    let ray = camera_point(u, v, d, k);
    let dot3 = |a: &[f32], b: &[f32]| a[0] * b[0] + a[1] * b[1] + a[2] * b[2];
    let nn = dot3(&n, &n).sqrt() * dot3(&ray[..3], &ray[..3]).sqrt();
    if nn.is_nan() || nn <= 0.0 {
        return 1.0;
    }
    (dot3(&n, &ray[..3]).abs() / nn).max(MIN_COS)
}

/// One block's integration on the host (the shader's `integrate`, a frame at a time over the
/// block's voxels, which adds each voxel's terms in the same order).
struct Block<'a> {
    b: [i32; 3],
    samples: &'a [[f32; 2]],
    rgb: &'a [u32],
    to_cam: &'a [[f32; 4]],
    k: &'a [f32; 4],
    size: (usize, usize),
    voxel: f32,
    truncation: f32,
}

impl Block<'_> {
    /// Writes the block's (distance, weight) pairs to `tsdf` and colours to `colour`.
    fn integrate(&self, list: &[u32], tsdf: &mut [f32], colour: &mut [u32]) {
        let (w, h) = self.size;
        let k = self.k;
        let centres: Vec<[f32; 4]> = (0..BLOCK_VOXELS)
            .map(|l| {
                let g = voxel_of(self.b, l);
                [
                    (g[0] as f32 + 0.5) * self.voxel,
                    (g[1] as f32 + 0.5) * self.voxel,
                    (g[2] as f32 + 0.5) * self.voxel,
                    1.0,
                ]
            })
            .collect();
        let mut sums = vec![[0.0f32; 5]; BLOCK_VOXELS];
        for &f in list {
            let f = f as usize;
            let rows = &self.to_cam[f * 3..f * 3 + 3];
            for (c, acc) in centres.iter().zip(sums.iter_mut()) {
                let z = dot4(&rows[2], c);
                if z <= 0.0 {
                    continue;
                }
                let u = k[0] * dot4(&rows[0], c) / z + k[2];
                let v = k[3] - k[1] * dot4(&rows[1], c) / z;
                if u < 0.0 || v < 0.0 || u >= w as f32 || v >= h as f32 {
                    continue;
                }
                let px = f * h * w + v as usize * w + u as usize;
                let [d, wt] = self.samples[px];
                let s = d - z;
                if wt <= 0.0 || s < -self.truncation {
                    continue;
                }
                acc[0] += s.min(self.truncation) * wt;
                let p = unpack_rgb(self.rgb[px]);
                for a in 0..3 {
                    acc[2 + a] += p[a] * wt;
                }
                acc[1] += wt;
            }
        }
        for (l, acc) in sums.iter().enumerate() {
            let weight = acc[1];
            let (mut sdf, mut col) = (acc[0], [acc[2], acc[3], acc[4]]);
            if weight > 0.0 {
                sdf /= weight;
                col = col.map(|v| v / weight);
            }
            tsdf[2 * l] = sdf;
            tsdf[2 * l + 1] = weight;
            colour[l] = pack(col);
        }
    }
}

/// Every pixel's (depth, weight) as integration reads them: the weight cos(viewing angle) /
/// depth^2, the angle between the pixel's ray and the normal of the depth image's central
/// differences there (at least `MIN_COS`; 1 where a neighbour is missing), 0 for a depth that
/// is not valid or beyond `MAX_RANGE`.
pub fn pixel_weights(frames: &StageFrames, intr: &Intrinsics) -> Vec<[f32; 2]> {
    let (h, w) = (frames.height, frames.width);
    let k = kernel_intrinsics(intr);
    let mut out = vec![[0.0f32; 2]; frames.depth.len()];
    out.par_chunks_mut((h * w).max(1))
        .zip(frames.depth.par_chunks((h * w).max(1)))
        .for_each(|(o, depth)| {
            for (i, (o, &d)) in o.iter_mut().zip(depth).enumerate() {
                if valid_depth(d) && d <= MAX_RANGE {
                    *o = [d, cos_view(depth, w, h, i % w, i / w, d, &k) / (d * d)];
                } else {
                    *o = [d, 0.0];
                }
            }
        });
    out
}

/// A colour of 0..1 channels packed as the kernels pack it.
pub(crate) fn pack(c: [f32; 3]) -> u32 {
    let q = c.map(|v| floor(v * 255.0 + 0.5).clamp(0.0, 255.0) as u32);
    q[0] | q[1] << 8 | q[2] << 16
}

#[repr(C)]
#[derive(Clone, Copy, bytemuck::Pod, bytemuck::Zeroable)]
struct IntegrateParams {
    blocks: u32,
    first: u32,
    width: u32,
    height: u32,
    fx: f32,
    fy: f32,
    cx: f32,
    cy: f32,
    voxel: f32,
    truncation: f32,
    _pad: [f32; 2],
}

#[allow(clippy::too_many_arguments)]
fn integrate_gpu(
    dev: &Device,
    ctx: &GpuContext,
    layout: &Layout,
    frames: &StageFrames,
    intr: &Intrinsics,
    to_cam: &[[f32; 4]],
    voxel: f32,
    truncation: f32,
) -> Result<(Tensor, Tensor<u32>)> {
    let k = kernel_intrinsics(intr);
    let (f, h, w) = (frames.frames, frames.height, frames.width);
    let nb = layout.blocks.len();
    // As the shader's vec4<i32>: the same bits carried as u32.
    let blocks: Vec<u32> = layout
        .blocks
        .iter()
        .flat_map(|b| [b[0] as u32, b[1] as u32, b[2] as u32, 0])
        .collect();
    let blocks = dev.upload(&blocks, &[nb, 4])?;
    let offsets = dev.upload(&layout.offsets, &[nb + 1])?;
    let list = dev.upload(&layout.frames, &[layout.frames.len()])?;
    let samples = pixel_weights(frames, intr);
    let depth = dev.upload(bytemuck::cast_slice::<_, f32>(&samples), &[f * h * w, 2])?;
    let rgb_in = dev.upload(&pack_rgb(&frames.rgb), &[f * h * w])?;
    let to_cam = dev.upload(bytemuck::cast_slice::<_, f32>(to_cam), &[f * 3, 4])?;
    for (what, bytes) in [
        ("frame lists", offsets.len().max(list.len()) * 4),
        ("depth and weights", depth.len() * 4),
    ] {
        if bytes as u64 > ctx.max_binding() {
            return Err(shape_err!(
                "integrate",
                "{what} take {bytes} bytes, over the adapter's storage binding limit of {}",
                ctx.max_binding()
            ));
        }
    }
    let tsdf = Device::output_gpu::<f32>(ctx, &[nb, BLOCK_VOXELS * 2]);
    let rgb = Device::output_gpu::<u32>(ctx, &[nb, BLOCK_VOXELS]);
    let row_bytes = [16, BLOCK_VOXELS as u64 * 8, BLOCK_VOXELS as u64 * 4];
    for chunk in ctx.row_chunks(nb, &row_bytes, usize::MAX) {
        let params = IntegrateParams {
            blocks: chunk.len() as u32,
            first: chunk.start as u32,
            width: w as u32,
            height: h as u32,
            fx: k[0],
            fy: k[1],
            cx: k[2],
            cy: k[3],
            voxel,
            truncation,
            _pad: [0.0; 2],
        };
        let buffers = [
            device_rows("integrate", &blocks, chunk.clone())?,
            device_range("integrate", &offsets)?,
            device_range("integrate", &list)?,
            device_range("integrate", &depth)?,
            device_range("integrate", &rgb_in)?,
            device_range("integrate", &to_cam)?,
            device_rows("integrate", &tsdf, chunk.clone())?,
            device_rows("integrate", &rgb, chunk.clone())?,
        ];
        let groups = ctx.grid((chunk.len() * BLOCK_VOXELS / 256) as u32);
        ctx.dispatch(&INTEGRATE, &params, &buffers, groups);
    }
    let n = nb * BLOCK_VOXELS;
    Ok((
        tsdf.reshape(&[n, 2]).expect("same length"),
        rgb.reshape(&[n]).expect("same length"),
    ))
}
