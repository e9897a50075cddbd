//! Rule v3's first step under stated depth noise of a few centimetres (`FusionParams::median`,
//! from `median_from`), as KinectFusion filters each raw depth map before it tracks and fuses:
//! every valid depth replaced by the median of the valid depths in a square window around it
//! (`shaders/median.wgsl`, its native twin here). A median keeps a step edge where it is (the side holding the window's centre
//! holds most of the window) and, on a surface planar across the window, the centre's depth;
//! it divides independent pixel noise by about 3.2 at radius 2 ([`residual_noise`]). Structures
//! narrower than the radius go (a chair leg a pixel wide), and corners round off.

use crate::backend::{device_rows, Device};
use crate::error::{shape_err, Result};
use crate::gpu::{Access, Kernel};
use crate::perception::fuse::valid_depth;
use crate::scene::frames::StageFrames;
use crate::shaders;
use rayon::prelude::*;

static MEDIAN: Kernel = Kernel {
    shader: &shaders::MEDIAN,
    entry: "median",
    bindings: &[Access::Read, Access::ReadWrite],
};

/// The largest window radius (the shader's window holds 7 x 7 depths).
pub const MAX_RADIUS: usize = 3;

#[repr(C)]
#[derive(Clone, Copy, bytemuck::Pod, bytemuck::Zeroable)]
struct Params {
    frames: u32,
    width: u32,
    height: u32,
    radius: u32,
}

/// The noise a median of the (2 radius + 1)^2 independent Gaussian depths of deviation `sigma`
/// leaves: sqrt(pi / 2) sigma / sqrt(n), the median's asymptotic efficiency (0.31 sigma at
/// radius 2). It holds on surfaces planar across the window; at edges and on thin parts the
/// error is larger (`FusionParams::median_noise` is what the change rule assumes).
pub fn residual_noise(sigma: f32, radius: usize) -> f32 {
    let n = ((2 * radius + 1) * (2 * radius + 1)) as f32;
    std::f32::consts::FRAC_PI_2.sqrt() * sigma / n.sqrt()
}

/// `frames` with every valid depth replaced by the lower median of the valid depths within
/// `radius` pixels of it in its frame (a square window cut at the border); invalid depth stays.
pub fn median_depth(dev: &Device, frames: &StageFrames, radius: usize) -> Result<StageFrames> {
    let (f, h, w) = (frames.frames, frames.height, frames.width);
    let hw = h * w;
    if radius > MAX_RADIUS {
        return Err(shape_err!(
            "median",
            "radius {radius} is over the {MAX_RADIUS} the kernel's window holds"
        ));
    }
    if frames.depth.len() != f * hw {
        return Err(shape_err!(
            "median",
            "{} depths for {f} frames of {h} x {w}",
            frames.depth.len()
        ));
    }
    let depth = match dev {
        Device::Cpu(c) => {
            let mut out = c.alloc::<f32>(f * hw);
            out.par_chunks_mut(hw.max(1))
                .zip(frames.depth.par_chunks(hw.max(1)))
                .for_each(|(out, frame)| median_frame(frame, out, w, radius));
            out
        }
        Device::Gpu(ctx) => {
            let input = dev.upload(&frames.depth, &[f, hw])?;
            let out = Device::output_gpu::<f32>(ctx, &[f, hw]);
            let row = hw as u64 * 4;
            for chunk in ctx.row_chunks(f, &[row, row], usize::MAX) {
                let params = Params {
                    frames: chunk.len() as u32,
                    width: w as u32,
                    height: h as u32,
                    radius: radius as u32,
                };
                let buffers = [
                    device_rows("median", &input, chunk.clone())?,
                    device_rows("median", &out, chunk.clone())?,
                ];
                let groups = ctx.grid(((chunk.len() * hw) as u32).div_ceil(256));
                ctx.dispatch(&MEDIAN, &params, &buffers, groups);
            }
            dev.to_vec(&out)?
        }
    };
    Ok(StageFrames {
        depth,
        ..frames.clone()
    })
}

/// One frame (`w` pixels a row) of [`median_depth`], every element of `out` written. Valid
/// depths are positive and finite, so their bits order as the values do; the window is
/// selected as integers.
fn median_frame(frame: &[f32], out: &mut [f32], w: usize, radius: usize) {
    let h = frame.len() / w.max(1);
    let mut window = [0u32; (2 * MAX_RADIUS + 1) * (2 * MAX_RADIUS + 1)];
    for v in 0..h {
        let rows = v.saturating_sub(radius)..(v + radius + 1).min(h);
        for u in 0..w {
            let d = frame[v * w + u];
            if !valid_depth(d) {
                out[v * w + u] = d;
                continue;
            }
            let cols = u.saturating_sub(radius)..(u + radius + 1).min(w);
            let mut n = 0;
            for y in rows.clone() {
                for &q in &frame[y * w + cols.start..y * w + cols.end] {
                    if valid_depth(q) {
                        window[n] = q.to_bits();
                        n += 1;
                    }
                }
            }
            // The centre is valid, so the window is not empty.
            let (_, m, _) = window[..n].select_nth_unstable((n - 1) / 2);
            out[v * w + u] = f32::from_bits(*m);
        }
    }
}
