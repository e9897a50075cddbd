//! Element-wise maps: exact-erf GELU and the residual add (`shaders/elementwise.wgsl`).

use crate::backend::tensor::Tensor;
use crate::backend::Device;
use crate::backend::{device_range, device_rows, host};
use crate::error::shape_err;
use crate::error::Result;
use crate::gpu::{Access, Kernel};
use crate::shaders;
use rayon::prelude::*;

pub use super::math::{gelu_f32, gelu_grad_f32};

#[derive(Clone, Copy, Debug, PartialEq, Eq)]
pub enum Op {
    Gelu,
    Add,
    /// Add row `row` of a table `[rows, m]`, repeated over the operand (m divides its length).
    AddRow {
        row: usize,
    },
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
    m: u32,
    row: u32,
    offset: u32,
    _pad: [u32; 3],
}

/// Elements per parallel task on the native backend.
const CHUNK: usize = 1 << 14;

pub(crate) fn run(dev: &Device, op: Op, a: &Tensor, b: Option<&Tensor>) -> Result<Tensor> {
    let len = a.len();
    // Width of the repeated row (AddRow), else unused.
    let m = b.map_or(1, |b| b.last_dim().max(1));
    match (op, b) {
        (Op::Add, Some(b)) if a.shape() != b.shape() => {
            return Err(shape_err!(
                "add",
                "operands differ in shape: {:?} and {:?}",
                a.shape(),
                b.shape()
            ))
        }
        (Op::AddRow { row }, Some(b)) if row >= b.rows() || len % m != 0 => {
            return Err(shape_err!(
                "add_row",
                "row {row} of table {:?} cannot repeat over {:?}",
                b.shape(),
                a.shape()
            ))
        }
        (Op::Gelu, _) | (_, Some(_)) => {}
        (_, None) => return Err(shape_err!("elementwise", "{op:?} needs a second operand")),
    }
    match dev {
        Device::Cpu(cpu) => {
            let av = host("elementwise", a)?;
            let bv = b.map(|b| host("elementwise", b)).transpose()?;
            let mut out = cpu.alloc::<f32>(len);
            out.par_chunks_mut(CHUNK).enumerate().for_each(|(c, o)| {
                let base = c * CHUNK;
                let av = &av[base..base + o.len()];
                match (op, bv) {
                    (Op::Gelu, _) => {
                        o.copy_from_slice(av);
                        gelu_in_place(o);
                    }
                    (Op::Add, Some(bv)) => {
                        let bv = &bv[base..base + o.len()];
                        for ((o, &x), &y) in o.iter_mut().zip(av).zip(bv) {
                            *o = x + y;
                        }
                    }
                    (Op::AddRow { row }, Some(bv)) => {
                        let table_row = &bv[row * m..][..m];
                        for (i, (o, &x)) in o.iter_mut().zip(av).enumerate() {
                            *o = x + table_row[(base + i) % m];
                        }
                    }
                    (_, None) => unreachable!("checked above"),
                }
            });
            Ok(cpu.tensor(a.shape().to_vec(), out))
        }
        Device::Gpu(ctx) => {
            let out = Device::output_gpu(ctx, a.shape());
            let flat_a = a.reshape(&[len, 1]).expect("same length");
            let flat_out = out.reshape(&[len, 1]).expect("same length");
            let (code, row) = match op {
                Op::Gelu => (0, 0),
                Op::Add => (1, 0),
                Op::AddRow { row } => (2, row),
            };
            for chunk in ctx.row_chunks(len, &[4, 4, 4], usize::MAX) {
                let params = Params {
                    len: chunk.len() as u32,
                    op: code,
                    m: m as u32,
                    row: row as u32,
                    offset: chunk.start as u32,
                    _pad: [0; 3],
                };
                let b_range = match (op, b) {
                    (Op::AddRow { .. }, Some(table)) => device_range("elementwise", table)?,
                    _ => {
                        let flat_b = b.unwrap_or(a).reshape(&[len, 1]).expect("same length");
                        device_rows("elementwise", &flat_b, chunk.clone())?
                    }
                };
                let buffers = [
                    device_rows("elementwise", &flat_a, chunk.clone())?,
                    b_range,
                    device_rows("elementwise", &flat_out, chunk.clone())?,
                ];
                let groups = ctx.grid((chunk.len() as u32).div_ceil(256));
                ctx.dispatch(&MAP, &params, &buffers, groups);
            }
            Ok(out)
        }
    }
}

/// GELU over a slice in place, compiled for the widest vector unit the CPU has.
pub(crate) fn gelu_in_place(v: &mut [f32]) {
    #[inline(always)]
    fn body(v: &mut [f32]) {
        v.iter_mut().for_each(|x| *x = gelu_f32(*x));
    }
    #[cfg(target_arch = "x86_64")]
    {
        #[target_feature(enable = "avx2,fma")]
        fn avx2(v: &mut [f32]) {
            crate::ops::math::map8_in_place(v, |x| crate::ops::math::gelu8(x))
        }
        // SAFETY: each variant runs only where its features were detected. (Intrinsics on
        // both: the generic body under an AVX-512 target feature once had its loop compiled
        // out of line without FMA, a libm `fmaf` call per step.)
        match crate::ops::isa::Isa::detect() {
            crate::ops::isa::Isa::Avx512 => return unsafe { crate::ops::math::gelu_in_place16(v) },
            crate::ops::isa::Isa::Avx2 => return unsafe { avx2(v) },
            crate::ops::isa::Isa::Portable => {}
        }
    }
    body(v)
}

/// GELU of every element of a host slice, on all threads, vectorised (the training tape's).
pub fn gelu_vec(z: &[f32]) -> Vec<f32> {
    let mut out = z.to_vec();
    out.par_chunks_mut(CHUNK).for_each(gelu_in_place);
    out
}

/// `dy * gelu'(z)` element-wise, on all threads, vectorised: the backward of GELU.
/// # Panics
/// If the two are not of one length.
pub fn gelu_backward(dy: &[f32], z: &[f32]) -> Vec<f32> {
    assert_eq!(
        dy.len(),
        z.len(),
        "gelu_backward: gradient and pre-activation lengths"
    );
    #[inline(always)]
    fn body(o: &mut [f32], z: &[f32]) {
        o.iter_mut()
            .zip(z)
            .for_each(|(g, &v)| *g *= gelu_grad_f32(v));
    }
    let mut out = dy.to_vec();
    out.par_chunks_mut(CHUNK)
        .zip(z.par_chunks(CHUNK))
        .for_each(|(o, z)| {
            #[cfg(target_arch = "x86_64")]
            {
                use crate::ops::{isa::Isa, math};
                // SAFETY: as in `gelu_in_place`.
                match Isa::detect() {
                    Isa::Avx512 => return unsafe { math::gelu_backward16(o, z) },
                    Isa::Avx2 => return unsafe { math::gelu_backward8(o, z) },
                    Isa::Portable => {}
                }
            }
            body(o, z)
        });
    out
}

/// Exact-erf GELU in f64 (the reference): x/2 erfc(-x/sqrt 2).
pub fn gelu_f64(x: f64) -> f64 {
    0.5 * x * libm::erfc(-std::f64::consts::FRAC_1_SQRT_2 * x)
}

/// f64 references of the maps; for AddRow, `b` is the table and `m` its row width.
pub fn reference(op: Op, a: &[f32], b: Option<&[f32]>, m: usize) -> Vec<f64> {
    match op {
        Op::Gelu => a.iter().map(|&x| gelu_f64(x as f64)).collect(),
        Op::Add => {
            let b = b.expect("add needs two operands");
            a.iter()
                .zip(b)
                .map(|(&x, &y)| x as f64 + y as f64)
                .collect()
        }
        Op::AddRow { row } => {
            let b = b.expect("add_row needs a table");
            a.iter()
                .enumerate()
                .map(|(i, &x)| x as f64 + b[row * m + i % m] as f64)
                .collect()
        }
    }
}
