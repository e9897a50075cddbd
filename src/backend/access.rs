//! How a kernel reaches a tensor's storage: its host elements (the native twins) or its GPU
//! buffer (the dispatches), with an error that names the op when the tensor lives elsewhere.

use super::tensor::{Element, Tensor};
use crate::error::{shape_err, Error, Result};
use crate::gpu::{BufferRange, GpuContext};

/// The host elements of `t`, or an error if it lives on the GPU.
pub fn host<'a, T: Element>(op: &'static str, t: &'a Tensor<T>) -> Result<&'a [T]> {
    t.host().ok_or(Error::WrongDevice {
        op,
        found: "gpu",
        expected: "cpu",
    })
}

/// The GPU buffer of `t`, or an error if it lives on the host.
pub fn device_range<T: Element>(op: &'static str, t: &Tensor<T>) -> Result<BufferRange> {
    t.gpu_range().ok_or(Error::WrongDevice {
        op,
        found: "cpu",
        expected: "gpu",
    })
}

/// Rows `rows` of `t` (as `[rows, last_dim]`), or an error if it lives on the host.
pub fn device_rows<T: Element>(
    op: &'static str,
    t: &Tensor<T>,
    rows: std::ops::Range<usize>,
) -> Result<BufferRange> {
    t.gpu_rows(rows).ok_or(Error::WrongDevice {
        op,
        found: "cpu",
        expected: "gpu",
    })
}

/// Checks that a whole tensor fits one binding (weights, gathered sources).
pub fn check_binding<T: Element>(
    op: &'static str,
    ctx: &GpuContext,
    what: &str,
    t: &Tensor<T>,
) -> Result<()> {
    let bytes = (t.len() * std::mem::size_of::<T>()) as u64;
    if bytes > ctx.max_binding() {
        return Err(shape_err!(
            op,
            "{what} {:?} takes {bytes} bytes, over the adapter's storage binding limit of {}",
            t.shape(),
            ctx.max_binding()
        ));
    }
    Ok(())
}
