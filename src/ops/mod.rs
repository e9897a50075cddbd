//! The tensor ops the denoiser needs, written once for every backend.
//!
//! Each family lives in its own file with its three implementations side by side: the WGSL
//! dispatch (`shaders/<family>.wgsl`), the native twin (the `cpu` backend) and an f64 reference
//! used by the tests. Model code calls the methods of [`Device`] and never knows which backend
//! runs them. Tensors are row-major; `[batch, tokens, d]` inputs are treated as `[rows, d]`.

pub mod attention;
pub mod elementwise;
mod fill;
pub mod gemm;
pub mod isa;
pub mod linear;
pub(crate) mod math;
pub mod norm;
pub mod rows;

use crate::backend::tensor::{Element, Storage, Tensor};
use crate::backend::Device;
use crate::error::Result;
use crate::gpu::GpuContext;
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

impl Device {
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
        linear::run(self, x, w, b, act, linear::Fused::default())
    }

    /// [`Device::linear`] fused with a LayerNorm of its input and a residual added last:
    /// `act(norm(x) W^T + b) + residual`.
    pub fn linear_fused(
        &self,
        x: &Tensor,
        w: &Tensor,
        b: Option<&Tensor>,
        act: Activation,
        fused: linear::Fused,
    ) -> Result<Tensor> {
        linear::run(self, x, w, b, act, fused)
    }

    /// The pre-norm feed-forward block `x + linear2(GELU(linear1(norm(x))))`: x `[.., d]`,
    /// norm gamma and beta `[d]`, linear1 weight `[h, d]` and bias `[h]`, linear2 `[d, h]` and
    /// `[d]`. The native backend runs large batches in row blocks whose hidden activations
    /// stay in cache, with the bits of the two layers run one after the other.
    pub fn feed_forward(
        &self,
        x: &Tensor,
        norm: (&Tensor, &Tensor, f32),
        linear1: (&Tensor, &Tensor),
        linear2: (&Tensor, &Tensor),
    ) -> Result<Tensor> {
        linear::feed_forward(self, x, norm, linear1, linear2)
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
    /// mask `[batch, tokens]` (1 = real) -> `[batch, tokens, d]`, zeros for padded queries;
    /// optionally an additive bias on the logits `[episodes, heads, tokens, tokens]` shared by
    /// each episode's `batch / episodes` scenes.
    pub fn attention(
        &self,
        qkv: &Tensor,
        mask: &Tensor<u32>,
        heads: usize,
        bias: Option<&Tensor>,
    ) -> Result<Tensor> {
        attention::run(self, qkv, mask, heads, bias)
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

/// `shape` with its last dimension replaced.
pub(crate) fn with_last(shape: &[usize], last: usize) -> Vec<usize> {
    let mut s = shape.to_vec();
    match s.last_mut() {
        Some(l) => *l = last,
        None => s.push(last),
    }
    s
}
