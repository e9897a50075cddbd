//! Gather and scatter of token rows (`shaders/rows.wgsl`): picking the query tokens out of a
//! scene for the decoder, and putting rows back.

use crate::backend::tensor::Tensor;
use crate::backend::Device;
use crate::backend::{check_binding, device_range, device_rows, host};
use crate::error::shape_err;
use crate::error::Result;
use crate::gpu::{Access, Kernel};
use crate::shaders;
use rayon::prelude::*;

static GATHER: Kernel = Kernel {
    shader: &shaders::ROWS,
    entry: "gather",
    bindings: &[Access::Read, Access::Read, Access::ReadWrite],
};
static SCATTER: Kernel = Kernel {
    shader: &shaders::ROWS,
    entry: "scatter",
    bindings: &[Access::Read, Access::Read, Access::ReadWrite],
};

#[repr(C)]
#[derive(Clone, Copy, bytemuck::Pod, bytemuck::Zeroable)]
struct Params {
    rows: u32,
    d: u32,
    limit: u32,
    _pad: u32,
}

fn check_idx(op: &'static str, idx: &Tensor<u32>) -> Result<usize> {
    if idx.shape().len() != 1 {
        return Err(shape_err!(op, "indices {:?} should be [m]", idx.shape()));
    }
    Ok(idx.len())
}

pub(crate) fn gather(dev: &Device, src: &Tensor, idx: &Tensor<u32>) -> Result<Tensor> {
    let m = check_idx("gather_rows", idx)?;
    let (rows, d) = (src.rows(), src.last_dim());
    let src2 = src.reshape(&[rows, d]).expect("same length");
    match dev {
        Device::Cpu(cpu) => {
            let (s, ix) = (host("gather_rows", src)?, host("gather_rows", idx)?);
            let mut out = cpu.alloc::<f32>(m * d);
            if d > 0 {
                out.par_chunks_mut(d).zip(ix).for_each(|(o, &i)| {
                    let i = i as usize;
                    if i < rows {
                        o.copy_from_slice(&s[i * d..][..d]);
                    } else {
                        o.fill(0.0);
                    }
                });
            }
            Ok(cpu.tensor(vec![m, d], out))
        }
        Device::Gpu(ctx) => {
            check_binding("gather_rows", ctx, "source", src)?;
            let out = Device::output_gpu(ctx, &[m, d]);
            let idx2 = idx.reshape(&[m, 1]).expect("same length");
            let src_range = device_range("gather_rows", &src2)?;
            for chunk in ctx.row_chunks(m, &[4, (d * 4) as u64], usize::MAX) {
                let params = Params {
                    rows: chunk.len() as u32,
                    d: d as u32,
                    limit: rows as u32,
                    _pad: 0,
                };
                let buffers = [
                    src_range.clone(),
                    device_rows("gather_rows", &idx2, chunk.clone())?,
                    device_rows("gather_rows", &out, chunk.clone())?,
                ];
                let groups = ctx.grid(((chunk.len() * d) as u32).div_ceil(256));
                ctx.dispatch(&GATHER, &params, &buffers, groups);
            }
            Ok(out)
        }
    }
}

pub(crate) fn scatter(
    dev: &Device,
    src: &Tensor,
    idx: &Tensor<u32>,
    rows: usize,
) -> Result<Tensor> {
    let m = check_idx("scatter_rows", idx)?;
    let d = src.last_dim();
    if src.rows() != m {
        return Err(shape_err!(
            "scatter_rows",
            "source {:?} has {} rows but there are {m} indices",
            src.shape(),
            src.rows()
        ));
    }
    match dev {
        Device::Cpu(cpu) => {
            let (s, ix) = (host("scatter_rows", src)?, host("scatter_rows", idx)?);
            check_distinct(ix, rows)?;
            // Rows no index names are zeros by definition, so start from zeros.
            let mut out = cpu.alloc::<f32>(rows * d);
            out.fill(0.0);
            for (r, &t) in ix.iter().enumerate() {
                let t = t as usize;
                if t < rows {
                    out[t * d..][..d].copy_from_slice(&s[r * d..][..d]);
                }
            }
            Ok(cpu.tensor(vec![rows, d], out))
        }
        Device::Gpu(ctx) => {
            // Two threads writing one row would race: the indices are read back and checked
            // first (a synchronisation; scatter_rows is on no hot path).
            check_distinct(&dev.to_vec(idx)?, rows)?;
            let out = Device::output_gpu(ctx, &[rows, d]);
            check_binding("scatter_rows", ctx, "destination", &out)?;
            let out_range = device_range("scatter_rows", &out)?;
            ctx.clear(&out_range.buffer, (rows * d * 4) as u64);
            let src2 = src.reshape(&[m, d]).expect("same length");
            let idx2 = idx.reshape(&[m, 1]).expect("same length");
            for chunk in ctx.row_chunks(m, &[4, (d * 4) as u64], usize::MAX) {
                let params = Params {
                    rows: chunk.len() as u32,
                    d: d as u32,
                    limit: rows as u32,
                    _pad: 0,
                };
                let buffers = [
                    device_rows("scatter_rows", &src2, chunk.clone())?,
                    device_rows("scatter_rows", &idx2, chunk.clone())?,
                    out_range.clone(),
                ];
                let groups = ctx.grid(((chunk.len() * d) as u32).div_ceil(256));
                ctx.dispatch(&SCATTER, &params, &buffers, groups);
            }
            Ok(out)
        }
    }
}

/// References (exact: copies only).
pub fn gather_reference(src: &[f32], d: usize, idx: &[u32]) -> Vec<f64> {
    let rows = src.len().checked_div(d).unwrap_or(0);
    idx.iter()
        .flat_map(|&i| {
            let i = i as usize;
            (0..d).map(move |c| if i < rows { src[i * d + c] as f64 } else { 0.0 })
        })
        .collect()
}

/// An error unless every index under `rows` appears at most once (indices at or past `rows`
/// drop their source row and may repeat).
fn check_distinct(idx: &[u32], rows: usize) -> Result<()> {
    let mut seen = vec![false; rows];
    for &t in idx {
        let t = t as usize;
        if t < rows && std::mem::replace(&mut seen[t], true) {
            return Err(shape_err!("scatter_rows", "index {t} appears twice"));
        }
    }
    Ok(())
}

pub fn scatter_reference(src: &[f32], d: usize, idx: &[u32], rows: usize) -> Vec<f64> {
    let mut out = vec![0.0; rows * d];
    for (r, &t) in idx.iter().enumerate() {
        if (t as usize) < rows {
            for c in 0..d {
                out[t as usize * d + c] = src[r * d + c] as f64;
            }
        }
    }
    out
}

/// Backward of [`Device::gather_rows`]: dsrc `[rows, d]` with dout's row r added to row idx[r]
/// (in ascending r, so repeated indices sum deterministically).
pub fn gather_backward(dout: &[f32], idx: &[u32], rows: usize, d: usize) -> Vec<f32> {
    let mut dsrc = vec![0.0f32; rows * d];
    for (r, &i) in idx.iter().enumerate() {
        if (i as usize) < rows {
            for c in 0..d {
                dsrc[i as usize * d + c] += dout[r * d + c];
            }
        }
    }
    dsrc
}
