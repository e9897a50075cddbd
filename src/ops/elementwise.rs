//! Element-wise maps: exact-erf GELU and the residual add (`shaders/elementwise.wgsl`).

use super::{device_rows, host, host_tensor, shape_err};
use crate::backend::Device;
use crate::error::Result;
use crate::gpu::{Access, Kernel};
use crate::shaders;
use crate::tensor::Tensor;
use rayon::prelude::*;

#[derive(Clone, Copy, Debug, PartialEq, Eq)]
pub enum Op {
    Gelu,
    Add,
}

static MAP: Kernel = Kernel {
    shader: &shaders::ELEMENTWISE,
    entry: "map",
    bindings: &[Access::Read, Access::Read, Access::ReadWrite],
};

#[repr(C)]
#[derive(Clone, Copy, bytemuck::Pod, bytemuck::Zeroable)]
struct Params {
    len: u32,
    op: u32,
}

/// Elements per parallel task on the native backend.
const CHUNK: usize = 1 << 14;

pub(crate) fn run(dev: &Device, op: Op, a: &Tensor, b: Option<&Tensor>) -> Result<Tensor> {
    if let Some(b) = b {
        if a.shape() != b.shape() {
            return Err(shape_err!(
                "add",
                "operands differ in shape: {:?} and {:?}",
                a.shape(),
                b.shape()
            ));
        }
    }
    let len = a.len();
    match dev {
        Device::Cpu(cpu) => {
            let av = host("elementwise", a)?;
            let bv = b.map(|b| host("elementwise", b)).transpose()?;
            let mut out = cpu.alloc::<f32>(len);
            out.par_chunks_mut(CHUNK).enumerate().for_each(|(c, o)| {
                let base = c * CHUNK;
                let av = &av[base..base + o.len()];
                match bv {
                    None => o.iter_mut().zip(av).for_each(|(o, &x)| *o = gelu_f32(x)),
                    Some(bv) => {
                        let bv = &bv[base..base + o.len()];
                        for ((o, &x), &y) in o.iter_mut().zip(av).zip(bv) {
                            *o = x + y;
                        }
                    }
                }
            });
            Ok(host_tensor(a.shape().to_vec(), out))
        }
        Device::Gpu(ctx) => {
            let out = Device::output_gpu(ctx, a.shape());
            let flat_a = a.reshape(&[len, 1]).expect("same length");
            let flat_b = b.unwrap_or(a).reshape(&[len, 1]).expect("same length");
            let flat_out = out.reshape(&[len, 1]).expect("same length");
            for chunk in ctx.row_chunks(len, &[4, 4, 4], usize::MAX) {
                let params = Params {
                    len: chunk.len() as u32,
                    op: match op {
                        Op::Gelu => 0,
                        Op::Add => 1,
                    },
                };
                let buffers = [
                    device_rows("elementwise", &flat_a, chunk.clone())?,
                    device_rows("elementwise", &flat_b, chunk.clone())?,
                    device_rows("elementwise", &flat_out, chunk.clone())?,
                ];
                let groups = ctx.grid((chunk.len() as u32).div_ceil(256));
                ctx.dispatch(&MAP, &params, &buffers, groups);
            }
            Ok(out)
        }
    }
}

/// erfc through Numerical Recipes' Chebyshev fit (fractional error < 1.2e-7), the same formula
/// as `shaders/gelu.wgsl`.
fn erfc_f32(x: f32) -> f32 {
    let z = x.abs();
    let t = 1.0 / (1.0 + 0.5 * z);
    let poly = -1.265_512_2
        + t * (1.000_023_7
            + t * (0.374_091_96
                + t * (0.096_784_18
                    + t * (-0.186_288_06
                        + t * (0.278_868_07
                            + t * (-1.135_203_9
                                + t * (1.488_515_9 + t * (-0.822_152_23 + t * 0.170_872_77))))))));
    let r = t * (-z * z + poly).exp();
    if x >= 0.0 {
        r
    } else {
        2.0 - r
    }
}

/// Exact-erf GELU in f32 (the native backend's, matching the WGSL one).
pub fn gelu_f32(x: f32) -> f32 {
    0.5 * x * erfc_f32(-std::f32::consts::FRAC_1_SQRT_2 * x)
}

/// Exact-erf GELU in f64 (the reference): x/2 erfc(-x/sqrt 2).
pub fn gelu_f64(x: f64) -> f64 {
    0.5 * x * libm::erfc(-std::f64::consts::FRAC_1_SQRT_2 * x)
}

/// f64 references of the two maps.
pub fn reference(op: Op, a: &[f32], b: Option<&[f32]>) -> Vec<f64> {
    match op {
        Op::Gelu => a.iter().map(|&x| gelu_f64(x as f64)).collect(),
        Op::Add => {
            let b = b.expect("add needs two operands");
            a.iter()
                .zip(b)
                .map(|(&x, &y)| x as f64 + y as f64)
                .collect()
        }
    }
}
