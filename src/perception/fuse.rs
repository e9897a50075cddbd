//! Fusion (SPEC section 4): every depth pixel back-projected with its camera pose and
//! intrinsics into a world point (`shaders/fuse.wgsl` and its native twin). Points stay dense,
//! one per pixel with a validity flag, so a point's index is its pixel's and the differencing
//! that follows needs no compaction; [`fuse`] compacts them with colour and id for export.

use crate::backend::device_rows;
use crate::backend::tensor::Tensor;
use crate::backend::Device;
use crate::error::{Error, Result};
use crate::gpu::{Access, Kernel};
use crate::scene::camera::Intrinsics;
use crate::scene::frames::StageFrames;
use crate::shaders;
use rayon::prelude::*;
use std::io::Write;
use std::path::Path;

static FUSE: Kernel = Kernel {
    shader: &shaders::FUSE,
    entry: "fuse",
    bindings: &[
        Access::Read,
        Access::Read,
        Access::ReadWrite,
        Access::ReadWrite,
    ],
};

#[repr(C)]
#[derive(Clone, Copy, bytemuck::Pod, bytemuck::Zeroable)]
struct Params {
    frames: u32,
    width: u32,
    height: u32,
    _pad: u32,
    fx: f32,
    fy: f32,
    cx: f32,
    cy: f32,
}

/// Axis-aligned bounds (min, max) of a cloud's valid points.
pub type Bounds = [[f32; 3]; 2];

/// A stage fused on a device: `points [F*H*W, 4]` (x, y, z, 1 for a valid depth; zeros
/// otherwise), and what differencing needs of its frames: `depth [F, H*W]`, the
/// world-to-camera rows `world_to_cam [F*3, 4]`, the colours `rgb [F*H*W]` packed as
/// r | g << 8 | b << 16, and each camera's centre and viewing direction (host side).
pub struct Fused {
    pub points: Tensor,
    pub depth: Tensor,
    pub world_to_cam: Tensor,
    pub rgb: Tensor<u32>,
    pub cameras: Vec<Camera>,
    /// `None` when no pixel had a valid depth.
    pub bounds: Option<Bounds>,
    pub frames: usize,
    pub width: usize,
    pub height: usize,
    pub intrinsics: Intrinsics,
}

/// Where a frame's camera was and where it looked (unit vector), world frame.
#[derive(Clone, Copy, Debug, PartialEq)]
pub struct Camera {
    pub centre: [f32; 3],
    pub forward: [f32; 3],
}

/// A frame's rgb packed into one word a pixel (r | g << 8 | b << 16), as the kernels read it.
pub fn pack_rgb(rgb: &[u8]) -> Vec<u32> {
    rgb.chunks_exact(3)
        .map(|c| c[0] as u32 | (c[1] as u32) << 8 | (c[2] as u32) << 16)
        .collect()
}

/// An rgb word (r | g << 8 | b << 16) as 0..1 channels, as `shaders/project.wgsl` unpacks it.
pub fn unpack_rgb(c: u32) -> [f32; 3] {
    let unit = |shift: u32| UNIT[((c >> shift) & 255) as usize];
    [unit(0), unit(8), unit(16)]
}

/// `i as f32 / 255.0` for every byte i (a table: differencing unpacks a colour a point).
const UNIT: [f32; 256] = {
    let mut t = [0.0; 256];
    let mut i = 0;
    while i < 256 {
        t[i] = i as f32 / 255.0;
        i += 1;
    }
    t
};

/// The valid-depth test of SPEC section 4 (0, NaN and inf are skipped).
pub fn valid_depth(d: f32) -> bool {
    d.is_finite() && d > 0.0
}

/// The share of a stage's pixels that must hold a valid depth for it to be fused: below it
/// (a depth image all zero, negative or NaN, a unit or sign error) the stage would fuse to
/// almost nothing and differencing would find no change, an empty plan with no error.
pub const MIN_VALID_DEPTH_SHARE: f64 = 0.01;

/// Checks that `depth` (a stage's frames) has enough valid samples to fuse, and gives how
/// many: the message says how many it has and what counts as valid.
pub fn check_depth(depth: &[f32]) -> std::result::Result<usize, String> {
    let valid = depth.iter().filter(|&&d| valid_depth(d)).count();
    let need = ((depth.len() as f64 * MIN_VALID_DEPTH_SHARE).ceil() as usize).max(1);
    if valid >= need {
        return Ok(valid);
    }
    let (zero, negative, not_finite) = depth.iter().fold((0, 0, 0), |(z, n, f), &d| {
        (
            z + (d == 0.0) as usize,
            n + (d < 0.0) as usize,
            f + (!d.is_finite()) as usize,
        )
    });
    Err(format!(
        "depth valid (finite, above 0) in {valid} of {} samples; at least {need} ({}%) are needed \
         to fuse a stage ({zero} zero, {negative} negative, {not_finite} NaN or infinite)",
        depth.len(),
        100.0 * MIN_VALID_DEPTH_SHARE
    ))
}

/// The camera point of pixel (u, v) at z-depth d, in f32 as the kernel computes it.
pub(crate) fn camera_point(u: usize, v: usize, d: f32, k: &[f32; 4]) -> [f32; 4] {
    let x = (u as f32 + 0.5 - k[2]) / k[0] * d;
    let y = -((v as f32 + 0.5 - k[3]) / k[1]) * d;
    [x, y, d, 1.0]
}

/// a . b in the kernels' order (no FMA), shared with differencing.
pub(crate) fn dot4(a: &[f32; 4], b: &[f32; 4]) -> f32 {
    a[0] * b[0] + a[1] * b[1] + a[2] * b[2] + a[3] * b[3]
}

/// Rows 0..2 of each camera-to-world pose, and of its inverse (R^T, -R^T t).
pub(crate) fn pose_rows(poses: &[[[f32; 4]; 4]]) -> (Vec<[f32; 4]>, Vec<[f32; 4]>) {
    let mut to_world = Vec::with_capacity(poses.len() * 3);
    let mut to_cam = Vec::with_capacity(poses.len() * 3);
    for m in poses {
        to_world.extend_from_slice(&m[..3]);
        for r in 0..3 {
            let t: f32 = -(0..3).map(|c| m[c][r] * m[c][3]).sum::<f32>();
            to_cam.push([m[0][r], m[1][r], m[2][r], t]);
        }
    }
    (to_world, to_cam)
}

/// The world point of pixel (u, v) of the frame with camera-to-world rows `m`, at depth `z`,
/// as `origin + ray z` (the shader's form).
pub(crate) fn ray(m: &[[f32; 4]], u: usize, v: usize, k: &[f32; 4]) -> ([f32; 3], [f32; 3]) {
    let o = [m[0][3], m[1][3], m[2][3]];
    let c = camera_point(u, v, 1.0, k);
    let w = [dot4(&m[0], &c), dot4(&m[1], &c), dot4(&m[2], &c)];
    (o, [w[0] - o[0], w[1] - o[1], w[2] - o[2]])
}

/// floor(x) for |x| < 2^31, without the library call a baseline x86-64 build makes of it.
#[inline]
pub(crate) fn floor(x: f32) -> f32 {
    let t = x as i32 as f32;
    if t > x {
        t - 1.0
    } else {
        t
    }
}

/// An error unless `frames` match the camera `intr` and come with a pose each (`op` names the
/// caller).
pub(crate) fn check_posed(
    op: &'static str,
    frames: &StageFrames,
    poses: &[[[f32; 4]; 4]],
    intr: &Intrinsics,
) -> Result<()> {
    let (f, h, w) = (frames.frames, frames.height, frames.width);
    if (w, h) != (intr.width as usize, intr.height as usize) || poses.len() != f {
        return Err(Error::Shape {
            op,
            msg: format!(
                "frames are {f} x {h} x {w} with {} poses; intrinsics say {} x {}",
                poses.len(),
                intr.height,
                intr.width
            ),
        });
    }
    Ok(())
}

/// The intrinsics as the kernels take them: (fx, fy, cx, cy) in f32.
pub(crate) fn kernel_intrinsics(intr: &Intrinsics) -> [f32; 4] {
    [
        intr.fx as f32,
        intr.fy as f32,
        intr.cx as f32,
        intr.cy as f32,
    ]
}

/// Fuses one stage's frames on `dev`.
pub fn fuse_dense(dev: &Device, frames: &StageFrames, intr: &Intrinsics) -> Result<Fused> {
    fuse_posed(dev, frames, &frames.poses, intr)
}

/// Fuses one stage's frames on `dev` with other camera-to-world poses than theirs (as
/// `perception::register` refined them).
pub fn fuse_posed(
    dev: &Device,
    frames: &StageFrames,
    poses: &[[[f32; 4]; 4]],
    intr: &Intrinsics,
) -> Result<Fused> {
    let (f, h, w) = (frames.frames, frames.height, frames.width);
    check_posed("fuse", frames, poses, intr)?;
    let k = kernel_intrinsics(intr);
    let (to_world, to_cam) = pose_rows(poses);
    let depth = dev.upload(&frames.depth, &[f, h * w])?;
    let rgb = dev.upload(&pack_rgb(&frames.rgb), &[f * h * w])?;
    let cameras = cameras(poses);
    let world_to_cam = dev.upload(bytemuck::cast_slice::<_, f32>(&to_cam), &[f * 3, 4])?;
    let (points, bounds) = match dev {
        Device::Cpu(_) => {
            // Written in place a frame per task, each task's bounds folded on the way.
            let mut pts = vec![0.0f32; f * h * w * 4];
            // Per pixel of a frame: camera_point's ratios (x / z, y / z).
            let ratio_x: Vec<f32> = (0..h * w)
                .map(|i| camera_point(i % w, 0, 1.0, &k)[0])
                .collect();
            let ratio_y: Vec<f32> = (0..h * w)
                .map(|i| camera_point(0, i / w, 1.0, &k)[1])
                .collect();
            let bounds = pts
                .par_chunks_mut((h * w * 4).max(1))
                .enumerate()
                .map(|(fi, out)| {
                    let m = &to_world[fi * 3..fi * 3 + 3];
                    let depth = &frames.depth[fi * h * w..][..h * w];
                    let (mut lo, mut hi) = ([f32::INFINITY; 3], [f32::NEG_INFINITY; 3]);
                    let pixels = out.chunks_exact_mut(4).zip(depth);
                    for (i, (o, &d)) in pixels.enumerate() {
                        if valid_depth(d) {
                            // camera_point(u, v, d, &k), its ratios taken once.
                            let c = [ratio_x[i] * d, ratio_y[i] * d, d, 1.0];
                            let p = [dot4(&m[0], &c), dot4(&m[1], &c), dot4(&m[2], &c)];
                            for a in 0..3 {
                                lo[a] = lo[a].min(p[a]);
                                hi[a] = hi[a].max(p[a]);
                            }
                            o.copy_from_slice(&[p[0], p[1], p[2], 1.0]);
                        }
                    }
                    (lo[0] <= hi[0]).then_some([lo, hi])
                })
                .reduce(|| None, union);
            (dev.from_vec(pts, &[f * h * w, 4])?, bounds)
        }
        Device::Gpu(ctx) => {
            let points = Device::output_gpu::<f32>(ctx, &[f * h * w, 4]);
            let poses = dev.upload(bytemuck::cast_slice::<_, f32>(&to_world), &[f, 12])?;
            let keys = dev.upload::<u32>(&[u32::MAX, u32::MAX, u32::MAX, 0, 0, 0], &[6])?;
            let points_by_frame = points.reshape(&[f, h * w * 4]).expect("same length");
            let hw = (h * w) as u64;
            for chunk in ctx.row_chunks(f, &[hw * 4, 48, hw * 16], usize::MAX) {
                let params = Params {
                    frames: chunk.len() as u32,
                    width: w as u32,
                    height: h as u32,
                    _pad: 0,
                    fx: k[0],
                    fy: k[1],
                    cx: k[2],
                    cy: k[3],
                };
                let buffers = [
                    device_rows("fuse", &depth, chunk.clone())?,
                    device_rows("fuse", &poses, chunk.clone())?,
                    device_rows("fuse", &points_by_frame, chunk.clone())?,
                    keys.gpu_range().expect("gpu tensor"),
                ];
                let groups = ctx.grid(((chunk.len() as u64 * hw) as u32).div_ceil(256));
                ctx.dispatch(&FUSE, &params, &buffers, groups);
            }
            let keys = dev.to_vec(&keys)?;
            let bounds = (keys[0] <= keys[3]).then(|| {
                [
                    std::array::from_fn(|a| from_order_key(keys[a])),
                    std::array::from_fn(|a| from_order_key(keys[3 + a])),
                ]
            });
            (points, bounds)
        }
    };
    Ok(Fused {
        points,
        depth,
        world_to_cam,
        rgb,
        cameras,
        bounds,
        frames: f,
        width: w,
        height: h,
        intrinsics: *intr,
    })
}

/// The inverse of the kernel's order-preserving key.
fn from_order_key(k: u32) -> f32 {
    f32::from_bits(if k & 0x8000_0000 != 0 {
        k & 0x7fff_ffff
    } else {
        !k
    })
}

/// The bounds of two sets of points.
fn union(a: Option<Bounds>, b: Option<Bounds>) -> Option<Bounds> {
    match (a, b) {
        (Some([l0, h0]), Some([l1, h1])) => Some([
            std::array::from_fn(|i| l0[i].min(l1[i])),
            std::array::from_fn(|i| h0[i].max(h1[i])),
        ]),
        (x, None) | (None, x) => x,
    }
}

/// A world point cloud.
#[derive(Clone, Debug, Default, PartialEq)]
pub struct Cloud {
    pub xyz: Vec<[f32; 3]>,
    pub rgb: Vec<[u8; 3]>,
    pub ids: Vec<u32>,
    /// Pixels skipped for depth 0, NaN or infinite.
    pub skipped: usize,
}

/// The valid points of a stage with their colours and ids, fused natively.
pub fn fuse(frames: &StageFrames, intr: &Intrinsics) -> Cloud {
    let fused =
        fuse_dense(&Device::cpu(), frames, intr).expect("native fusion of consistent frames");
    let pts: &[[f32; 4]] = bytemuck::cast_slice(fused.points.host().expect("host tensor"));
    let mut cloud = Cloud::default();
    for (i, p) in pts.iter().enumerate() {
        if p[3] == 0.0 {
            cloud.skipped += 1;
            continue;
        }
        cloud.xyz.push([p[0], p[1], p[2]]);
        cloud.rgb.push([
            frames.rgb[i * 3],
            frames.rgb[i * 3 + 1],
            frames.rgb[i * 3 + 2],
        ]);
        cloud.ids.push(frames.ids[i]);
    }
    cloud
}

impl Cloud {
    /// Binary little-endian PLY (x, y, z float; red, green, blue uchar; id uint) for Open3D,
    /// MeshLab or CloudCompare.
    pub fn write_ply(&self, path: &Path) -> Result<()> {
        let mut bytes = Vec::with_capacity(64 + self.xyz.len() * 19);
        write!(
            bytes,
            "ply\nformat binary_little_endian 1.0\nelement vertex {}\nproperty float x\nproperty float y\nproperty float z\nproperty uchar red\nproperty uchar green\nproperty uchar blue\nproperty uint id\nend_header\n",
            self.xyz.len()
        )
        .expect("in memory");
        for ((p, c), id) in self.xyz.iter().zip(&self.rgb).zip(&self.ids) {
            for v in p {
                bytes.extend_from_slice(&v.to_le_bytes());
            }
            bytes.extend_from_slice(c);
            bytes.extend_from_slice(&id.to_le_bytes());
        }
        crate::io::write_atomic(path, &bytes)
    }
}

/// How close (metres, and cosine of the angle between viewing directions) the other stage's
/// camera must be to a frame's for version 2's colour test to compare the two.
const SAME_VIEW_DISTANCE: f32 = 0.3;
const SAME_VIEW_COS: f32 = 0.966;
/// `nearest` of a frame without a frame of the other stage close enough.
pub(crate) const NO_FRAME: u32 = u32::MAX;

/// The cameras (centre, forward axis) of camera-to-world poses.
pub(crate) fn cameras(poses: &[[[f32; 4]; 4]]) -> Vec<Camera> {
    poses
        .iter()
        .map(|m| Camera {
            centre: [m[0][3], m[1][3], m[2][3]],
            forward: [m[0][2], m[1][2], m[2][2]],
        })
        .collect()
}

/// For each camera of `a`, the camera of `b` nearest in position that looks the same way
/// (within `SAME_VIEW_DISTANCE` and about 15 degrees), or `NO_FRAME`.
pub fn nearest_views(a: &[Camera], b: &[Camera]) -> Vec<u32> {
    a.iter()
        .map(|ca| {
            let dist = |cb: &Camera| {
                (0..3)
                    .map(|k| (ca.centre[k] - cb.centre[k]).powi(2))
                    .sum::<f32>()
                    .sqrt()
            };
            b.iter()
                .enumerate()
                .filter(|(_, cb)| {
                    dist(cb) <= SAME_VIEW_DISTANCE
                        && (0..3).map(|k| ca.forward[k] * cb.forward[k]).sum::<f32>()
                            >= SAME_VIEW_COS
                })
                .min_by(|x, y| dist(x.1).total_cmp(&dist(y.1)))
                .map_or(NO_FRAME, |(i, _)| i as u32)
        })
        .collect()
}
