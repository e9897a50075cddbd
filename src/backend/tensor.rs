//! Tensors: a shape and its elements, on the host or in a GPU buffer.

use crate::gpu::{BufferRange, PooledBuffer};
use std::sync::Arc;

/// Element types a tensor can hold: `f32` values, `u32` masks and indices.
pub trait Element: bytemuck::Pod + Send + Sync + std::fmt::Debug + 'static {
    const NAME: &'static str;
}
impl Element for f32 {
    const NAME: &'static str = "f32";
}
impl Element for u32 {
    const NAME: &'static str = "u32";
}

pub(crate) enum Storage<T: Element> {
    Cpu(Arc<HostVec<T>>),
    Gpu(Arc<PooledBuffer>),
}

/// Host storage; op outputs return their allocation to the native backend's pool on drop.
pub(crate) struct HostVec<T: Element> {
    pub data: Vec<T>,
    pub pool: Option<Arc<crate::backend::HostPool>>,
    /// A form derived from the data on first use and kept with it, on tensors that own their
    /// storage (the native GEMM's packed weights).
    pub derived: std::sync::OnceLock<Box<dyn std::any::Any + Send + Sync>>,
}

impl<T: Element> HostVec<T> {
    pub fn new(data: Vec<T>, pool: Option<Arc<crate::backend::HostPool>>) -> Self {
        Self {
            data,
            pool,
            derived: std::sync::OnceLock::new(),
        }
    }
}

impl<T: Element> std::ops::Deref for HostVec<T> {
    type Target = [T];
    fn deref(&self) -> &[T] {
        &self.data
    }
}

impl<T: Element> Drop for HostVec<T> {
    fn drop(&mut self) {
        if let Some(pool) = &self.pool {
            pool.give_back(std::mem::take(&mut self.data));
        }
    }
}

impl<T: Element> Clone for Storage<T> {
    fn clone(&self) -> Self {
        match self {
            Storage::Cpu(v) => Storage::Cpu(Arc::clone(v)),
            Storage::Gpu(b) => Storage::Gpu(Arc::clone(b)),
        }
    }
}

/// A dense row-major tensor. Cloning shares the storage.
pub struct Tensor<T: Element = f32> {
    shape: Vec<usize>,
    pub(crate) storage: Storage<T>,
}

impl<T: Element> Clone for Tensor<T> {
    fn clone(&self) -> Self {
        Self {
            shape: self.shape.clone(),
            storage: self.storage.clone(),
        }
    }
}

impl<T: Element> std::fmt::Debug for Tensor<T> {
    fn fmt(&self, f: &mut std::fmt::Formatter<'_>) -> std::fmt::Result {
        write!(
            f,
            "Tensor<{}>{:?} on {}",
            T::NAME,
            self.shape,
            self.location()
        )
    }
}

impl<T: Element> Tensor<T> {
    pub(crate) fn new(shape: Vec<usize>, storage: Storage<T>) -> Self {
        Self { shape, storage }
    }

    pub fn shape(&self) -> &[usize] {
        &self.shape
    }

    pub fn len(&self) -> usize {
        self.shape.iter().product()
    }

    pub fn is_empty(&self) -> bool {
        self.len() == 0
    }

    /// The last dimension (the feature width of `[batch, tokens, d]`); 1 for a scalar.
    pub fn last_dim(&self) -> usize {
        self.shape.last().copied().unwrap_or(1)
    }

    /// The product of all dimensions but the last: the number of rows.
    pub fn rows(&self) -> usize {
        let n = self.shape.len();
        if n == 0 {
            1
        } else {
            self.shape[..n - 1].iter().product()
        }
    }

    /// The same elements under another shape with as many elements.
    pub fn reshape(&self, shape: &[usize]) -> Option<Self> {
        (shape.iter().product::<usize>() == self.len()).then(|| Self {
            shape: shape.to_vec(),
            storage: self.storage.clone(),
        })
    }

    pub(crate) fn location(&self) -> &'static str {
        match self.storage {
            Storage::Cpu(_) => "cpu",
            Storage::Gpu(_) => "gpu",
        }
    }

    /// The host storage of a tensor that owns it (uploaded, not an op's pooled output): the
    /// long-lived tensors, such as weights, that may keep derived forms.
    pub(crate) fn owned_host(&self) -> Option<&HostVec<T>> {
        match &self.storage {
            Storage::Cpu(v) if v.pool.is_none() => Some(v),
            _ => None,
        }
    }

    pub(crate) fn host(&self) -> Option<&[T]> {
        match &self.storage {
            Storage::Cpu(v) => Some(v),
            Storage::Gpu(_) => None,
        }
    }

    /// The whole tensor as a binding range, when it lives on the GPU.
    pub(crate) fn gpu_range(&self) -> Option<BufferRange> {
        match &self.storage {
            Storage::Gpu(b) => Some(BufferRange::whole(
                b.buffer(),
                (self.len() * std::mem::size_of::<T>()) as u64,
            )),
            Storage::Cpu(_) => None,
        }
    }

    /// Rows `rows` of the tensor (viewed as `[rows, last_dim]`) as a binding range.
    pub(crate) fn gpu_rows(&self, rows: std::ops::Range<usize>) -> Option<BufferRange> {
        let row_bytes = (self.last_dim() * std::mem::size_of::<T>()) as u64;
        self.gpu_range().map(|r| BufferRange {
            offset: rows.start as u64 * row_bytes,
            size: (rows.len() as u64 * row_bytes).max(4),
            buffer: r.buffer,
        })
    }
}
