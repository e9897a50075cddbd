//! Differencing (SPEC section 4): the points of each stage that the other stage does not
//! explain, with a native twin for each kernel.
//! - Version 1 (`shaders/voxel.wgsl`): one dense occupancy bitset per stage over a grid covering
//!   both stages' bounds (one bit a voxel: a house at 5 cm is a few hundred KB, so the grid
//!   never needs chunking); a point is changed when the other stage has no point near it and
//!   saw through it. It loses whatever lies within a voxel or two of the surface under it.
//! - Version 2 (`shaders/project.wgsl`): every point is projected into the other stage's
//!   frames; changed when a frame saw through it, or when the nearest-pose frame saw the same
//!   place at the same depth in another colour (a credit card on a table), with margins that
//!   grow with range and depth noise. Colour changes carry the depth gap that tells an object
//!   lying on a surface from the surface it revealed (`perception::pipeline` drops the latter).
//!
//! The dense points are chunked under the binding limit.

mod observed;

use super::caps::through_stride;
use super::fuse::{dot4, nearest_views, valid_depth, Bounds, Fused};
use crate::backend::Device;
use crate::backend::{check_binding, device_range, device_rows};
use crate::error::{shape_err, Result};
use crate::gpu::{Access, BufferRange, GpuContext, Kernel};
use crate::shaders;
use clap::ValueEnum;
use observed::View;
use rayon::prelude::*;
use serde::{Deserialize, Serialize};
use std::sync::atomic::{AtomicU32, Ordering};

static OCCUPY: Kernel = Kernel {
    shader: &shaders::VOXEL,
    entry: "occupy",
    bindings: &[Access::Read, Access::ReadWrite],
};
static PROJECT: Kernel = Kernel {
    shader: &shaders::PROJECT,
    entry: "project",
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
static DIFFERENCE: Kernel = Kernel {
    shader: &shaders::VOXEL,
    entry: "difference",
    bindings: &[
        Access::Read,
        Access::ReadWrite,
        Access::Read,
        Access::Read,
        Access::ReadWrite,
        Access::ReadWrite,
    ],
};

/// Which rule decides that a point changed (a record without one is version 1's).
#[derive(Clone, Copy, Debug, Default, PartialEq, Eq, Serialize, Deserialize, ValueEnum)]
#[serde(rename_all = "lowercase")]
pub enum Rule {
    /// Version 1: no point of the other stage in the 27 voxels around, and seen through.
    /// (The serde default, for records that predate the rule.)
    #[default]
    V1,
    /// Version 2: projected into the other stage's frames, seen through or recoloured.
    V2,
    /// Version 3: version 2's rule and changes, each changed point placed on its stage's fused
    /// surface (`perception::tsdf`, `perception::raycast::refuse`) for the mixtures; under
    /// depth noise colour helps decide revealed surfaces (`perception::revealed`), and
    /// components seen in too few frames are noise (`FusionParams::min_views`).
    V3,
}

/// Differencing parameters; the defaults are the best measured (see `Default`). Fields after
/// `margin` are version 2's (absent from settings recorded before it: serde defaults, which
/// read as version 1).
#[derive(Clone, Copy, Debug, PartialEq, Serialize, Deserialize)]
pub struct DiffParams {
    /// Voxel edge, metres (version 1's occupancy; components use it in both).
    pub voxel: f32,
    /// How much farther the other stage must have seen through a point, metres (version 2:
    /// at zero range; also the half-width of "the same place").
    pub margin: f32,
    #[serde(default)]
    pub rule: Rule,
    /// Version 2: the margin grows by this much per metre of camera depth.
    #[serde(default)]
    pub margin_per_metre: f32,
    /// Version 2: the standard deviation of the depth noise; three of it join the margin.
    #[serde(default)]
    pub depth_noise: f32,
    /// Version 2: rgb distance (0..1 a channel) above which the same place counts as changed.
    #[serde(default = "default_colour")]
    pub colour: f32,
}

fn default_colour() -> f32 {
    0.02
}

/// The best measured on the first 200 validation episodes of benchmark v2 (README,
/// "Perception"): version 2 at 2 cm voxels, a 3 cm margin growing 1 cm a metre.
impl Default for DiffParams {
    fn default() -> Self {
        Self {
            voxel: 0.02,
            margin: 0.03,
            rule: Rule::V3,
            margin_per_metre: 0.01,
            depth_noise: 0.0,
            colour: default_colour(),
        }
    }
}

impl DiffParams {
    /// Version 1's rule with `voxel` and its 5 cm margin.
    pub fn v1(voxel: f32) -> Self {
        Self {
            voxel,
            margin: 0.05,
            rule: Rule::V1,
            margin_per_metre: 0.0,
            depth_noise: 0.0,
            colour: default_colour(),
        }
    }

    /// Version 2's margin at zero range: the base plus three standard deviations of noise.
    pub fn base_margin(&self) -> f32 {
        self.margin + 3.0 * self.depth_noise
    }
}

/// The voxel grid: voxel of x is floor(x * inv_voxel) - origin, linear index (x * ny + y) * nz
/// + z, with a one-voxel margin around the bounds it covers.
#[derive(Clone, Copy, Debug, PartialEq)]
pub struct Grid {
    pub origin: [i32; 3],
    pub dims: [u32; 3],
    pub inv_voxel: f32,
}

/// Grids above this many voxels are refused (a 2^31-bit set is 256 MB).
const MAX_VOXELS: u64 = 1 << 31;

impl Grid {
    pub fn covering(bounds: &[Bounds], voxel: f32) -> Result<Self> {
        if !(voxel > 0.0 && voxel.is_finite()) {
            return Err(shape_err!(
                "difference",
                "voxel size {voxel} m is not positive"
            ));
        }
        let inv_voxel = 1.0 / voxel;
        let cell = |x: f32| (x * inv_voxel).floor();
        let mut lo = [i32::MAX; 3];
        let mut hi = [i32::MIN; 3];
        for b in bounds {
            for a in 0..3 {
                let (l, h) = (cell(b[0][a]), cell(b[1][a]));
                if !(l.abs() < 1e8 && h.abs() < 1e8) {
                    return Err(shape_err!("difference", "points at {b:?} are too far out"));
                }
                lo[a] = lo[a].min(l as i32 - 1);
                hi[a] = hi[a].max(h as i32 + 1);
            }
        }
        if bounds.is_empty() {
            lo = [0; 3];
            hi = [0; 3];
        }
        let dims: [u32; 3] = std::array::from_fn(|a| (hi[a] - lo[a] + 1) as u32);
        let voxels = dims.iter().map(|&d| d as u64).product::<u64>();
        if voxels > MAX_VOXELS {
            return Err(shape_err!(
                "difference",
                "a {dims:?} grid of {voxel} m voxels is over {MAX_VOXELS} voxels"
            ));
        }
        Ok(Self {
            origin: lo,
            dims,
            inv_voxel,
        })
    }

    pub fn voxels(&self) -> usize {
        self.dims.iter().map(|&d| d as usize).product()
    }

    pub fn voxel_of(&self, x: &[f32]) -> [i32; 3] {
        std::array::from_fn(|a| (x[a] * self.inv_voxel).floor() as i32 - self.origin[a])
    }

    pub fn linear(&self, v: [i32; 3]) -> u32 {
        (v[0] as u32 * self.dims[1] + v[1] as u32) * self.dims[2] + v[2] as u32
    }
}

/// What changed between the stages: for each side, the changed points' pixel indices
/// (ascending) and world positions. Side 0 is D_w (walkthrough points gone in the unshuffle
/// stage), side 1 D_u (unshuffle points that are new).
#[derive(Clone, Debug, PartialEq)]
pub struct Change {
    pub grid: Grid,
    /// Per side: the changed points' pixel indices (frame-major), ascending, each once.
    pub index: [Vec<u32>; 2],
    pub xyz: [Vec<[f32; 3]>; 2],
    /// Per changed point: `SEEN_THROUGH` when the other stage saw through it, else (version 2's
    /// colour changes) the other stage's depth at the same place minus the point's.
    pub gap: [Vec<f32>; 2],
}

impl Change {
    /// Every `stride[side]`-th changed point of each side (in pixel order).
    pub fn thinned(mut self, stride: [usize; 2]) -> Self {
        fn every<T: Copy>(v: &mut Vec<T>, stride: usize) {
            *v = v.iter().step_by(stride).copied().collect();
        }
        for side in 0..2 {
            if stride[side] > 1 {
                every(&mut self.index[side], stride[side]);
                every(&mut self.xyz[side], stride[side]);
                every(&mut self.gap[side], stride[side]);
            }
        }
        self
    }
}

/// The gap of a point that the other stage saw through.
pub const SEEN_THROUGH: f32 = 1e30;

#[repr(C)]
#[derive(Clone, Copy, bytemuck::Pod, bytemuck::Zeroable)]
struct Params {
    points: u32,
    first: u32,
    frames: u32,
    capacity: u32,
    origin: [i32; 3],
    _pad0: u32,
    dims: [u32; 3],
    _pad1: u32,
    inv_voxel: f32,
    margin: f32,
    width: u32,
    height: u32,
    fx: f32,
    fy: f32,
    cx: f32,
    cy: f32,
}

fn params(grid: &Grid, p: &DiffParams, other: &Fused) -> Params {
    let k = &other.intrinsics;
    Params {
        points: 0,
        first: 0,
        frames: other.frames as u32,
        capacity: 0,
        origin: grid.origin,
        _pad0: 0,
        dims: grid.dims,
        _pad1: 0,
        inv_voxel: grid.inv_voxel,
        margin: p.margin,
        width: other.width as u32,
        height: other.height as u32,
        fx: k.fx as f32,
        fy: k.fy as f32,
        cx: k.cx as f32,
        cy: k.cy as f32,
    }
}

/// Differences two fused stages (walkthrough, unshuffle) on `dev`, which fused them.
pub fn difference(dev: &Device, stages: [&Fused; 2], p: &DiffParams) -> Result<Change> {
    let bounds: Vec<Bounds> = stages.iter().filter_map(|s| s.bounds).collect();
    let grid = Grid::covering(&bounds, p.voxel)?;
    if p.rule != Rule::V1 {
        return project(dev, grid, stages, p);
    }
    let mut index: [Vec<u32>; 2] = Default::default();
    let mut xyz: [Vec<[f32; 3]>; 2] = Default::default();
    match dev {
        Device::Cpu(_) => {
            let host = |f: &Fused| -> Vec<[f32; 4]> {
                bytemuck::cast_slice(f.points.host().expect("native tensors")).to_vec()
            };
            let points = stages.map(host);
            let bits = points.each_ref().map(|pts| occupancy(&grid, pts));
            for side in 0..2 {
                let other = stages[1 - side];
                let prm = params(&grid, p, other);
                let depth = other.depth.host().expect("native tensors");
                let to_cam: &[[f32; 4]] =
                    bytemuck::cast_slice(other.world_to_cam.host().expect("native tensors"));
                let found: Vec<(u32, [f32; 3])> = points[side]
                    .par_iter()
                    .enumerate()
                    .filter(|(_, x)| {
                        x[3] != 0.0
                            && !near_occupied(&grid, &bits[1 - side], x)
                            && seen_free(&prm, depth, to_cam, x)
                    })
                    .map(|(i, x)| (i as u32, [x[0], x[1], x[2]]))
                    .collect();
                (index[side], xyz[side]) = found.into_iter().unzip();
            }
        }
        Device::Gpu(ctx) => {
            let words = grid.voxels().div_ceil(32);
            let bits = [0, 1].map(|_| {
                let b = ctx.lease((words * 4) as u64);
                ctx.clear(b.buffer(), (words * 4) as u64);
                b
            });
            let bits_range = |s: usize| BufferRange::whole(bits[s].buffer(), (words * 4) as u64);
            let rows = |f: &Fused| ctx.row_chunks(f.points.rows(), &[16], usize::MAX);
            for side in 0..2 {
                let prm = params(&grid, p, stages[side]);
                for chunk in rows(stages[side]) {
                    let buffers = [
                        device_rows("difference", &stages[side].points, chunk.clone())?,
                        bits_range(side),
                    ];
                    let prm = Params {
                        points: chunk.len() as u32,
                        first: chunk.start as u32,
                        ..prm
                    };
                    ctx.dispatch(
                        &OCCUPY,
                        &prm,
                        &buffers,
                        ctx.grid((chunk.len() as u32).div_ceil(256)),
                    );
                }
            }
            for side in 0..2 {
                let other = stages[1 - side];
                check_binding("difference", ctx, "the other stage's depth", &other.depth)?;
                (index[side], xyz[side]) =
                    difference_gpu(ctx, &grid, p, stages[side], other, bits_range(1 - side))?;
            }
        }
    }
    let gap = index.each_ref().map(|i| vec![SEEN_THROUGH; i.len()]);
    debug_assert!(index.iter().all(|i| i.windows(2).all(|w| w[0] < w[1])));
    Ok(Change {
        grid,
        index,
        xyz,
        gap,
    })
}

fn difference_gpu(
    ctx: &GpuContext,
    grid: &Grid,
    p: &DiffParams,
    this: &Fused,
    other: &Fused,
    other_bits: BufferRange,
) -> Result<(Vec<u32>, Vec<[f32; 3]>)> {
    let n = this.points.rows();
    let capacity = n.min((ctx.max_binding() / 16) as usize).max(1);
    let changed = ctx.lease((capacity * 16) as u64);
    let counter = ctx.upload(&[0u8; 4]);
    let prm = params(grid, p, other);
    for chunk in ctx.row_chunks(n, &[16], usize::MAX) {
        let buffers = [
            device_rows("difference", &this.points, chunk.clone())?,
            other_bits.clone(),
            device_range("difference", &other.depth)?,
            device_range("difference", &other.world_to_cam)?,
            BufferRange::whole(changed.buffer(), (capacity * 16) as u64),
            BufferRange::whole(counter.buffer(), 4),
        ];
        let prm = Params {
            points: chunk.len() as u32,
            first: chunk.start as u32,
            capacity: capacity as u32,
            ..prm
        };
        ctx.dispatch(
            &DIFFERENCE,
            &prm,
            &buffers,
            ctx.grid((chunk.len() as u32).div_ceil(256)),
        );
    }
    let mut rows = appended(ctx, &counter, &changed, capacity, 1)?;
    rows.sort_unstable_by_key(|r| r[3].to_bits());
    Ok(rows
        .iter()
        .map(|r| (r[3].to_bits(), [r[0], r[1], r[2]]))
        .unzip())
}

#[repr(C)]
#[derive(Clone, Copy, bytemuck::Pod, bytemuck::Zeroable)]
struct ProjectParams {
    points: u32,
    first: u32,
    frames: u32,
    capacity: u32,
    width: u32,
    height: u32,
    pixels_a: u32,
    /// The other stage's frames tested for seen-through are every `stride`-th
    /// (`caps::through_stride`).
    stride: u32,
    fx: f32,
    fy: f32,
    cx: f32,
    cy: f32,
    margin: f32,
    margin_per_metre: f32,
    colour: f32,
    _pad1: f32,
}

/// Version 2 on both sides.
fn project(dev: &Device, grid: Grid, stages: [&Fused; 2], p: &DiffParams) -> Result<Change> {
    let mut index: [Vec<u32>; 2] = Default::default();
    let mut xyz: [Vec<[f32; 3]>; 2] = Default::default();
    let mut gap: [Vec<f32>; 2] = Default::default();
    for side in 0..2 {
        let (this, other) = (stages[side], stages[1 - side]);
        let nearest = nearest_views(&this.cameras, &other.cameras);
        let k = &other.intrinsics;
        let prm = ProjectParams {
            points: 0,
            first: 0,
            frames: other.frames as u32,
            capacity: 0,
            width: other.width as u32,
            height: other.height as u32,
            pixels_a: (this.width * this.height).max(1) as u32,
            stride: through_stride(other.frames) as u32,
            fx: k.fx as f32,
            fy: k.fy as f32,
            cx: k.cx as f32,
            cy: k.cy as f32,
            margin: p.base_margin(),
            margin_per_metre: p.margin_per_metre,
            colour: p.colour,
            _pad1: 0.0,
        };
        let mut rows = match dev {
            Device::Cpu(_) => {
                fn host(t: &crate::backend::tensor::Tensor) -> &[f32] {
                    t.host().expect("native tensors")
                }
                let points: &[[f32; 4]] = bytemuck::cast_slice(host(&this.points));
                let view = View {
                    p: &prm,
                    depth: host(&other.depth),
                    rgb: other.rgb.host().expect("native tensors"),
                    to_cam: bytemuck::cast_slice(host(&other.world_to_cam)),
                    colour_squared: observed::sqrt_at_most(prm.colour),
                };
                let rgb_a = this.rgb.host().expect("native tensors");
                debug_assert_eq!(points.len(), rgb_a.len(), "a colour a point");
                // A frame of points a task, each judged against that frame's nearest.
                let (pixels, view) = (prm.pixels_a as usize, &view);
                points
                    .par_chunks(pixels)
                    .zip(rgb_a.par_chunks(pixels))
                    .enumerate()
                    .flat_map_iter(|(f, (frame, colours))| {
                        view.judge_frame(frame, colours, nearest[f], f * pixels)
                    })
                    .collect::<Vec<_>>()
            }
            Device::Gpu(ctx) => project_gpu(ctx, &prm, this, other, &nearest)?,
        };
        rows.sort_unstable_by_key(|r| r.0);
        for (i, x, g) in rows {
            index[side].push(i);
            xyz[side].push(x);
            gap[side].push(g);
        }
    }
    debug_assert!(index.iter().all(|i| i.windows(2).all(|w| w[0] < w[1])));
    Ok(Change {
        grid,
        index,
        xyz,
        gap,
    })
}

fn project_gpu(
    ctx: &GpuContext,
    prm: &ProjectParams,
    this: &Fused,
    other: &Fused,
    nearest: &[u32],
) -> Result<Vec<(u32, [f32; 3], f32)>> {
    for (what, t) in [
        ("depth", &other.depth),
        ("camera rows", &other.world_to_cam),
    ] {
        check_binding("difference", ctx, what, t)?;
    }
    for (what, t) in [
        ("this stage's colours", &this.rgb),
        ("the other's colours", &other.rgb),
    ] {
        check_binding("difference", ctx, what, t)?;
    }
    let n = this.points.rows();
    let capacity = n.min((ctx.max_binding() / 32) as usize).max(1);
    let changed = ctx.lease((capacity * 32) as u64);
    let counter = ctx.upload(&[0u8; 4]);
    let nearest_bytes = (nearest.len() * 4) as u64;
    let nearest = ctx.upload(bytemuck::cast_slice(nearest));
    for chunk in ctx.row_chunks(n, &[16], usize::MAX) {
        let buffers = [
            device_rows("difference", &this.points, chunk.clone())?,
            this.rgb.gpu_range().expect("gpu tensor"),
            device_range("difference", &other.depth)?,
            other.rgb.gpu_range().expect("gpu tensor"),
            device_range("difference", &other.world_to_cam)?,
            BufferRange::whole(nearest.buffer(), nearest_bytes.max(4)),
            BufferRange::whole(changed.buffer(), (capacity * 32) as u64),
            BufferRange::whole(counter.buffer(), 4),
        ];
        let prm = ProjectParams {
            points: chunk.len() as u32,
            first: chunk.start as u32,
            capacity: capacity as u32,
            ..*prm
        };
        ctx.dispatch(
            &PROJECT,
            &prm,
            &buffers,
            ctx.grid((chunk.len() as u32).div_ceil(256)),
        );
    }
    let rows = appended(ctx, &counter, &changed, capacity, 2)?;
    Ok(rows
        .chunks_exact(2)
        .map(|r| (r[0][3].to_bits(), [r[0][0], r[0][1], r[0][2]], r[1][0]))
        .collect())
}

/// The rows a kernel appended to `changed` (`per_point` vec4 rows a point), as many points as
/// `counter` says; an error when they overflowed its `capacity` points.
fn appended(
    ctx: &GpuContext,
    counter: &crate::gpu::PooledBuffer,
    changed: &crate::gpu::PooledBuffer,
    capacity: usize,
    per_point: usize,
) -> Result<Vec<[f32; 4]>> {
    let count = u32::from_le_bytes(
        ctx.read(&BufferRange::whole(counter.buffer(), 4))?[..4]
            .try_into()
            .expect("4 bytes"),
    ) as usize;
    if count > capacity {
        return Err(shape_err!(
            "difference",
            "{count} changed points, over the {capacity} one binding holds"
        ));
    }
    if count == 0 {
        return Ok(Vec::new());
    }
    Ok(bytemuck::pod_collect_to_vec(&ctx.read(&BufferRange {
        buffer: changed.buffer().clone(),
        offset: 0,
        size: (count * 16 * per_point) as u64,
    })?))
}

/// The occupancy bitset of a dense cloud.
pub fn occupancy(grid: &Grid, points: &[[f32; 4]]) -> Vec<u32> {
    let bits: Vec<AtomicU32> = (0..grid.voxels().div_ceil(32))
        .map(|_| AtomicU32::new(0))
        .collect();
    points.par_iter().filter(|x| x[3] != 0.0).for_each(|x| {
        let l = grid.linear(grid.voxel_of(x));
        bits[(l >> 5) as usize].fetch_or(1 << (l & 31), Ordering::Relaxed);
    });
    bits.into_iter().map(AtomicU32::into_inner).collect()
}

/// Whether the voxel of `x` or one of its 26 neighbours is set in `bits`.
pub fn near_occupied(grid: &Grid, bits: &[u32], x: &[f32; 4]) -> bool {
    let v = grid.voxel_of(x);
    (-1..=1).any(|dx| {
        (-1..=1).any(|dy| {
            (-1..=1).any(|dz| {
                let l = grid.linear([v[0] + dx, v[1] + dy, v[2] + dz]);
                bits[(l >> 5) as usize] & (1 << (l & 31)) != 0
            })
        })
    })
}

/// Whether some frame of the other stage saw through `x`: it projects inside the image, and the
/// depth measured there is beyond x's by more than the margin.
fn seen_free(p: &Params, depth: &[f32], to_cam: &[[f32; 4]], x: &[f32; 4]) -> bool {
    let c = [x[0], x[1], x[2], 1.0];
    (0..p.frames as usize).any(|f| {
        let z = dot4(&to_cam[f * 3 + 2], &c);
        if z <= 0.0 {
            return false;
        }
        let u = p.fx * dot4(&to_cam[f * 3], &c) / z + p.cx;
        let v = p.cy - p.fy * dot4(&to_cam[f * 3 + 1], &c) / z;
        if u < 0.0 || v < 0.0 || u >= p.width as f32 || v >= p.height as f32 {
            return false;
        }
        let d = depth[(f * p.height as usize + v as usize) * p.width as usize + u as usize];
        valid_depth(d) && d > z + p.margin
    })
}
