//! Reading a stage's volume back (`shaders/raycast.wgsl` and its native twin): every pixel's
//! depth and colour where its ray crosses the fused surface near the depth it measured, and
//! [`refuse`], which blends a stage's depth with the volume's by their noise.

use super::tsdf::{integrate, pack, FusionParams, Layout, Volume, MAX_RANGE};
use crate::backend::{check_binding, device_range, device_rows, Device};
use crate::error::{shape_err, Result};
use crate::gpu::{Access, Kernel};
use crate::perception::fuse::{
    check_posed, floor, kernel_intrinsics, pose_rows, ray, unpack_rgb, valid_depth,
};
use crate::scene::camera::Intrinsics;
use crate::scene::frames::StageFrames;
use crate::shaders;
use rayon::prelude::*;

static RENDER: Kernel = Kernel {
    shader: &shaders::RAYCAST,
    entry: "render",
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

/// Ray-march steps and regula-falsi refinements (the shader's constants).
const STEPS: u32 = 256;
const REFINE: u32 = 1;

/// A volume's voxels on the host, with what sampling needs.
struct Field<'a> {
    layout: &'a Layout,
    tsdf: &'a [f32],
    rgb: &'a [u32],
    inv_voxel: f32,
}

impl Field<'_> {
    /// The trilinear sample at world point `x` (signed distance, and colour if `want_rgb`);
    /// `None` unless all eight voxels around it hold weight.
    #[inline]
    fn sample(&self, x: [f32; 3], want_rgb: bool) -> Option<(f32, [f32; 3])> {
        let q: [f32; 3] = std::array::from_fn(|a| x[a] * self.inv_voxel - 0.5);
        let q0 = q.map(floor);
        let t: [f32; 3] = std::array::from_fn(|a| q[a] - q0[a]);
        let g0 = q0.map(|v| v as i32);
        // The eight voxels lie in one block unless the stencil crosses its faces: one lookup.
        let first = self.layout.voxel_at(g0)?;
        let inside = g0.iter().all(|&g| g & 7 != 7);
        let (mut sdf, mut rgb) = (0.0f32, [0.0f32; 3]);
        for c in 0..8usize {
            let o = [c & 1, (c >> 1) & 1, c >> 2];
            let k = if inside {
                first + o[0] + 8 * o[1] + 64 * o[2]
            } else {
                self.layout
                    .voxel_at(std::array::from_fn(|a| g0[a] + o[a] as i32))?
            };
            let (v, weight) = (self.tsdf[2 * k], self.tsdf[2 * k + 1]);
            if weight <= 0.0 {
                return None;
            }
            let w3: [f32; 3] = std::array::from_fn(|a| if o[a] == 1 { t[a] } else { 1.0 - t[a] });
            let w = w3[0] * w3[1] * w3[2];
            sdf += w * v;
            if want_rgb {
                let p = unpack_rgb(self.rgb[k]);
                for a in 0..3 {
                    rgb[a] += w * p[a];
                }
            }
        }
        Some((sdf, rgb))
    }

    /// Where the ray `origin + ray z` crosses the surface nearest to the measured depth `d`,
    /// within `truncation` of it: (depth, packed colour), as the shader's `render` finds it.
    fn cross(
        &self,
        origin: [f32; 3],
        ray: [f32; 3],
        d: f32,
        reach: (f32, f32),
        colour: bool,
    ) -> Option<(f32, u32)> {
        let (voxel, truncation) = reach;
        let at = |z: f32| -> [f32; 3] { std::array::from_fn(|a| origin[a] + ray[a] * z) };
        let refine = |(mut a, mut fa): (f32, f32), (mut b, mut fb): (f32, f32)| {
            for _ in 0..REFINE {
                let m = a + (b - a) * fa / (fa - fb);
                let Some((sm, _)) = self.sample(at(m), false) else {
                    break;
                };
                if sm > 0.0 {
                    (a, fa) = (m, sm);
                } else {
                    (b, fb) = (m, sm);
                }
            }
            a + (b - a) * fa / (fa - fb)
        };
        let half = 0.5 * voxel;
        let (mut z, mut s) = (d, self.sample(at(d), false)?.0);
        let forward = s > 0.0;
        let mut hit = None;
        for _ in 0..STEPS {
            let next = if forward {
                z + half.max(0.5 * s)
            } else {
                z - half.max(-0.5 * s)
            };
            if (next - d).abs() > truncation {
                break;
            }
            let Some((n, _)) = self.sample(at(next), false) else {
                break;
            };
            if forward && n <= 0.0 {
                hit = Some(refine((z, s), (next, n)));
                break;
            }
            if !forward && n > 0.0 {
                hit = Some(refine((next, n), (z, s)));
                break;
            }
            (z, s) = (next, n);
        }
        let hit = hit.filter(|&h| h > 0.0)?;
        self.sample(at(hit), colour).map(|(_, c)| (hit, pack(c)))
    }
}

#[repr(C)]
#[derive(Clone, Copy, bytemuck::Pod, bytemuck::Zeroable)]
struct Params {
    pixels: u32,
    _pad0: u32,
    width: u32,
    height: u32,
    fx: f32,
    fy: f32,
    cx: f32,
    cy: f32,
    voxel: f32,
    inv_voxel: f32,
    truncation: f32,
    shift: u32,
    origin: [i32; 3],
    mask: u32,
    max_range: f32,
    colour: u32,
    _pad: [u32; 2],
}

/// The pixels of `frames` (at `poses`) read back from `volume`, all of them or the frame-major
/// indices `pixels`: each one's depth where its ray crosses the surface nearest to its own
/// depth, within the truncation distance (0 where it does not, or its own depth is not valid
/// or beyond `MAX_RANGE`), and with `colour` the volume's colour there (packed; 0 otherwise).
/// An index past the frames is an error.
pub fn render(
    dev: &Device,
    volume: &Volume,
    frames: &StageFrames,
    poses: &[[[f32; 4]; 4]],
    intr: &Intrinsics,
    colour: bool,
    pixels: Option<&[u32]>,
) -> Result<(Vec<f32>, Vec<u32>)> {
    let (f, h, w) = (frames.frames, frames.height, frames.width);
    check_posed("render", frames, poses, intr)?;
    let hw = h * w;
    let all: Vec<u32>;
    let pixels = match pixels {
        Some(p) => p,
        None => {
            all = (0..(f * hw) as u32).collect();
            &all
        }
    };
    if let Some(&p) = pixels.iter().find(|&&p| p as usize >= f * hw) {
        return Err(shape_err!(
            "render",
            "pixel {p} is past the {} pixels of the frames",
            f * hw
        ));
    }
    let n = pixels.len();
    if volume.layout.blocks.is_empty() || n == 0 {
        return Ok((vec![0.0; n], vec![0; n]));
    }
    let k = kernel_intrinsics(intr);
    let (voxel, truncation) = (volume.voxel, volume.truncation);
    let inv_voxel = 1.0 / voxel;
    match dev {
        Device::Cpu(_) => {
            let field = Field {
                layout: &volume.layout,
                tsdf: volume.tsdf.host().expect("native tensors"),
                rgb: volume.rgb.host().expect("native tensors"),
                inv_voxel,
            };
            let mut depth = vec![0.0f32; n];
            let mut rgb = vec![0u32; n];
            depth
                .par_chunks_mut(256)
                .zip(rgb.par_chunks_mut(256))
                .zip(pixels.par_chunks(256))
                .for_each(|((dr, cr), list)| {
                    for (j, &p) in list.iter().enumerate() {
                        let p = p as usize;
                        let d = frames.depth[p];
                        if !valid_depth(d) || d > MAX_RANGE {
                            continue;
                        }
                        let (fi, i) = (p / hw, p % hw);
                        let (o, r) = ray(&poses[fi][..3], i % w, i / w, &k);
                        if let Some((z, c)) = field.cross(o, r, d, (voxel, truncation), colour) {
                            dr[j] = z;
                            cr[j] = c;
                        }
                    }
                });
            Ok((depth, rgb))
        }
        Device::Gpu(ctx) => {
            let (to_world, _) = pose_rows(poses);
            let listed: Vec<f32> = pixels.iter().map(|&p| frames.depth[p as usize]).collect();
            let raw = dev.upload(&listed, &[n, 1])?;
            let index = dev.upload(pixels, &[n, 1])?;
            let to_world = dev.upload(bytemuck::cast_slice::<_, f32>(&to_world), &[f * 3, 4])?;
            let table = dev.upload(&volume.layout.table, &[volume.layout.table.len()])?;
            check_binding("render", ctx, "table", &table)?;
            check_binding("render", ctx, "volume", &volume.tsdf)?;
            check_binding("render", ctx, "volume colours", &volume.rgb)?;
            let depth = Device::output_gpu::<f32>(ctx, &[n, 1]);
            let rgb = Device::output_gpu::<u32>(ctx, &[n, 1]);
            let slots = volume.layout.table.len() / 2;
            for chunk in ctx.row_chunks(n, &[4], usize::MAX) {
                let params = Params {
                    pixels: chunk.len() as u32,
                    _pad0: 0,
                    width: w as u32,
                    height: h as u32,
                    fx: k[0],
                    fy: k[1],
                    cx: k[2],
                    cy: k[3],
                    voxel,
                    inv_voxel,
                    truncation,
                    shift: volume.layout.shift(),
                    origin: volume.layout.origin,
                    mask: (slots - 1) as u32,
                    max_range: MAX_RANGE,
                    colour: colour as u32,
                    _pad: [0; 2],
                };
                let buffers = [
                    device_rows("render", &index, chunk.clone())?,
                    device_rows("render", &raw, chunk.clone())?,
                    device_range("render", &to_world)?,
                    device_range("render", &table)?,
                    device_range("render", &volume.tsdf)?,
                    device_range("render", &volume.rgb)?,
                    device_rows("render", &depth, chunk.clone())?,
                    device_rows("render", &rgb, chunk.clone())?,
                ];
                let groups = ctx.grid((chunk.len() as u32).div_ceil(256));
                ctx.dispatch(&RENDER, &params, &buffers, groups);
            }
            Ok((dev.to_vec(&depth)?, dev.to_vec(&rgb)?))
        }
    }
}

/// What fusing a stage took and gave.
#[derive(Clone, Copy, Debug, Default, PartialEq)]
pub struct Refused {
    pub blocks: usize,
    /// Bytes of the volume on its device.
    pub bytes: usize,
    /// Pixels with a valid depth within `MAX_RANGE`, and those of them whose ray crossed the
    /// fused surface (the others keep their own depth).
    pub pixels: usize,
    pub crossed: usize,
    /// The standard deviation of the depth noise left (metres), as `blend` models it.
    pub noise: f32,
}

/// The error of the fused surface's depth against exact depth, per metre of voxel edge
/// (measured: 2.65 mm rms at 2 cm voxels, `kernels_tests/fusion.rs`; trilinear interpolation
/// rounds corners and thin objects off).
pub const FUSED_ERROR_PER_VOXEL: f32 = 0.13;
/// Independent views a point of the fused surface averages, in effect (measured: 2 cm noise
/// leaves 8.7 mm rms beside the 2.65 mm of discretisation, and 20^2 / (8.7^2 - 2.65^2) is
/// about 6).
pub const EFFECTIVE_VIEWS: f32 = 6.0;

/// How much of the fused depth a pixel takes, and the noise left, for frames of depth noise
/// `sigma` and a volume of voxel `voxel`: the inverse-variance mean of the measured depth
/// (variance sigma^2) and the fused one (discretisation plus sigma^2 / EFFECTIVE_VIEWS).
/// Exact depth (sigma 0) is kept as it is. (The error left is heavier-tailed than a
/// Gaussian's: its 99th percentile is 4 of these deviations, at edges and thin parts.)
pub fn blend(sigma: f32, voxel: f32) -> (f32, f32) {
    if sigma <= 0.0 {
        return (0.0, 0.0);
    }
    let raw = sigma * sigma;
    let fused = (FUSED_ERROR_PER_VOXEL * voxel).powi(2) + raw / EFFECTIVE_VIEWS;
    (raw / (raw + fused), (raw * fused / (raw + fused)).sqrt())
}

/// `frames` at `poses` as their volume sees them: every depth within `MAX_RANGE` (with
/// `focus`, every one of those frame-major pixels; the volume is then built only where they
/// read it) moved towards the fused surface along its ray as far as the depth noise `noise`
/// (standard deviation, metres; it also widens the truncation) makes the fused depth the
/// better estimate ([`blend`]); with `p.colour` every such pixel's colour becomes the volume's.
pub fn refuse(
    dev: &Device,
    frames: &StageFrames,
    poses: &[[[f32; 4]; 4]],
    intr: &Intrinsics,
    p: &FusionParams,
    noise: f32,
    focus: Option<&[u32]>,
) -> Result<(StageFrames, Refused)> {
    let (share, left) = blend(noise, p.voxel);
    if share == 0.0 && !p.colour {
        // Nothing of the volume would be taken.
        return Ok((frames.clone(), Refused::default()));
    }
    let truncation = p.truncation_at(noise);
    let volume = integrate(dev, frames, poses, intr, p.voxel, truncation, focus)?;
    let all: Vec<u32>;
    let pixels = match focus {
        Some(f) => f,
        None => {
            all = (0..frames.depth.len() as u32).collect();
            &all
        }
    };
    let (depth, rgb) = render(dev, &volume, frames, poses, intr, p.colour, Some(pixels))?;
    let mut out = frames.clone();
    let mut stats = Refused {
        blocks: volume.layout.blocks.len(),
        bytes: volume.bytes(),
        noise: left,
        ..Refused::default()
    };
    for (j, &i) in pixels.iter().enumerate() {
        let (i, d) = (i as usize, frames.depth[i as usize]);
        if !valid_depth(d) || d > MAX_RANGE {
            continue;
        }
        stats.pixels += 1;
        if depth[j] > 0.0 {
            stats.crossed += 1;
            out.depth[i] = d + share * (depth[j] - d);
            if p.colour {
                let c = rgb[j];
                out.rgb[i * 3..i * 3 + 3].copy_from_slice(&[
                    c as u8,
                    (c >> 8) as u8,
                    (c >> 16) as u8,
                ]);
            }
        }
    }
    Ok((out, stats))
}
