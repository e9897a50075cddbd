//! The tensor ops the denoiser needs, written once for every backend.
//!
//! Each family lives in its own file with its three implementations side by side: the WGSL
//! dispatch (`shaders/<family>.wgsl`), the native twin (the `cpu` backend) and an f64 reference
//! used by the tests. Model code calls the methods of [`Device`] and never knows which backend
//! runs them. Tensors are row-major; `[batch, tokens, d]` inputs are treated as `[rows, d]`.

pub mod attention;
pub mod elementwise;
mod fill;
pub mod linear;
pub mod norm;
pub mod rows;

use crate::backend::Device;
use crate::error::{shape_err, Error, Result};
use crate::gpu::{BufferRange, GpuContext};
use crate::tensor::{Element, HostVec, Storage, Tensor};
use std::sync::Arc;

/// Activation fused into a linear layer's epilogue.
#[derive(Clone, Copy, Debug, PartialEq, Eq, Default, serde::Serialize, serde::Deserialize)]
#[serde(rename_all = "lowercase")]
pub enum Activation {
    #[default]
    None,
    /// Exact (erf) GELU, PyTorch's default `approximate="none"`.
    Gelu,
}

/// An error unless `shape` holds exactly `len` elements.
fn check_len(op: &'static str, shape: &[usize], len: usize) -> Result<()> {
    let n: usize = shape.iter().product();
    if n != len {
        return Err(shape_err!(
            op,
            "shape {shape:?} holds {n} elements but {len} were given"
        ));
    }
    Ok(())
}

impl Device {
    /// Copies `data` to the device as a tensor of `shape`.
    pub fn upload<T: Element>(&self, data: &[T], shape: &[usize]) -> Result<Tensor<T>> {
        match self {
            Device::Cpu(_) => self.from_vec(data.to_vec(), shape),
            Device::Gpu(ctx) => {
                check_len("upload", shape, data.len())?;
                Ok(Tensor::new(
                    shape.to_vec(),
                    Storage::Gpu(Arc::new(ctx.upload(bytemuck::cast_slice(data)))),
                ))
            }
        }
    }

    /// `data` as a tensor of `shape`: moved without a copy on the native backend, uploaded on
    /// a GPU.
    pub fn from_vec<T: Element>(&self, data: Vec<T>, shape: &[usize]) -> Result<Tensor<T>> {
        match self {
            Device::Cpu(_) => {
                check_len("upload", shape, data.len())?;
                Ok(Tensor::new(
                    shape.to_vec(),
                    Storage::Cpu(Arc::new(HostVec { data, pool: None })),
                ))
            }
            Device::Gpu(_) => self.upload(&data, shape),
        }
    }

    /// Copies a tensor back to the host (submitting recorded GPU work first).
    pub fn to_vec<T: Element>(&self, t: &Tensor<T>) -> Result<Vec<T>> {
        match (&t.storage, self) {
            (Storage::Cpu(v), _) => Ok(v.data.clone()),
            (Storage::Gpu(_), Device::Gpu(ctx)) => {
                if t.is_empty() {
                    return Ok(Vec::new());
                }
                let range = t.gpu_range().expect("gpu tensor");
                let bytes = ctx.read(&BufferRange {
                    size: (t.len() * std::mem::size_of::<T>()) as u64,
                    ..range
                });
                Ok(bytemuck::pod_collect_to_vec(&bytes))
            }
            (Storage::Gpu(_), Device::Cpu(_)) => Err(Error::WrongDevice {
                op: "to_vec",
                found: "gpu",
                expected: "cpu",
            }),
        }
    }

    /// An output tensor of `shape` whose contents the op will write (NaN bits when poisoning).
    /// Elements are 4 bytes (f32 or u32), which the fill kernel's word pattern relies on.
    pub(crate) fn output_gpu<T: Element>(ctx: &GpuContext, shape: &[usize]) -> Tensor<T> {
        const { assert!(std::mem::size_of::<T>() == 4) };
        let n: usize = shape.iter().product();
        let buffer = ctx.lease((n * 4) as u64);
        if ctx.poison() {
            fill::fill(ctx, buffer.buffer(), n, 0x7fc0_0000);
        }
        Tensor::new(shape.to_vec(), Storage::Gpu(Arc::new(buffer)))
    }

    /// Linear layer `x W^T + b` with an optional fused activation.
    /// x `[.., k]`, w `[n, k]`, b `[n]` -> `[.., n]`.
    pub fn linear(
        &self,
        x: &Tensor,
        w: &Tensor,
        b: Option<&Tensor>,
        act: Activation,
    ) -> Result<Tensor> {
        linear::run(self, x, w, b, act)
    }

    /// LayerNorm over the last axis. x `[.., d]`, gamma and beta `[d]`.
    pub fn layer_norm(
        &self,
        x: &Tensor,
        gamma: &Tensor,
        beta: &Tensor,
        eps: f32,
    ) -> Result<Tensor> {
        norm::run(self, x, gamma, beta, eps)
    }

    /// Exact-erf GELU, element-wise.
    pub fn gelu(&self, x: &Tensor) -> Result<Tensor> {
        elementwise::run(self, elementwise::Op::Gelu, x, None)
    }

    /// Element-wise sum of two tensors of one shape (the residual connection).
    pub fn add(&self, a: &Tensor, b: &Tensor) -> Result<Tensor> {
        elementwise::run(self, elementwise::Op::Add, a, Some(b))
    }

    /// `x + table[row]`, the row repeated over x (its width must divide x's length): adds an
    /// embedding `[tokens, d]` or `[d]` to every scene of a batch.
    pub fn add_row(&self, x: &Tensor, table: &Tensor, row: usize) -> Result<Tensor> {
        elementwise::run(self, elementwise::Op::AddRow { row }, x, Some(table))
    }

    /// Multi-head self-attention core. qkv `[batch, tokens, 3d]` (PyTorch's in_proj output),
    /// mask `[batch, tokens]` (1 = real) -> `[batch, tokens, d]`, zeros for padded queries.
    pub fn attention(&self, qkv: &Tensor, mask: &Tensor<u32>, heads: usize) -> Result<Tensor> {
        attention::run(self, qkv, mask, heads)
    }

    /// `out[r] = src[idx[r]]`; an index past the end gives a zero row. src `[rows, d]`,
    /// idx `[m]` -> `[m, d]`.
    pub fn gather_rows(&self, src: &Tensor, idx: &Tensor<u32>) -> Result<Tensor> {
        rows::gather(self, src, idx)
    }

    /// `out[idx[r]] = src[r]` into `rows` zero rows; indices must be distinct, an index past
    /// the end drops its row. src `[m, d]`, idx `[m]` -> `[rows, d]`.
    pub fn scatter_rows(&self, src: &Tensor, idx: &Tensor<u32>, rows: usize) -> Result<Tensor> {
        rows::scatter(self, src, idx, rows)
    }
}

/// The host elements of `t`, or an error if it lives on the GPU.
pub(crate) fn host<'a, T: Element>(op: &'static str, t: &'a Tensor<T>) -> Result<&'a [T]> {
    t.host().ok_or(Error::WrongDevice {
        op,
        found: "gpu",
        expected: "cpu",
    })
}

/// The GPU buffer of `t`, or an error if it lives on the host.
pub(crate) fn device_range<T: Element>(op: &'static str, t: &Tensor<T>) -> Result<BufferRange> {
    t.gpu_range().ok_or(Error::WrongDevice {
        op,
        found: "cpu",
        expected: "gpu",
    })
}

/// Rows `rows` of `t` (as `[rows, last_dim]`), or an error if it lives on the host.
pub(crate) fn device_rows<T: Element>(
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
pub(crate) fn check_binding<T: Element>(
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

/// `shape` with its last dimension replaced.
pub(crate) fn with_last(shape: &[usize], last: usize) -> Vec<usize> {
    let mut s = shape.to_vec();
    match s.last_mut() {
        Some(l) => *l = last,
        None => s.push(last),
    }
    s
}
