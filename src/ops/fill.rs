//! Filling a buffer with one 32-bit pattern on the GPU (`shaders/fill.wgsl`).

use crate::gpu::{Access, BufferRange, GpuContext, Kernel};
use crate::shaders;

static FILL: Kernel = Kernel {
    shader: &shaders::FILL,
    entry: "fill",
    bindings: &[Access::ReadWrite],
};

#[repr(C)]
#[derive(Clone, Copy, bytemuck::Pod, bytemuck::Zeroable)]
struct Params {
    len: u32,
    bits: u32,
}

/// Records filling the first `len` words of `buffer` with `bits`.
pub(crate) fn fill(ctx: &GpuContext, buffer: &wgpu::Buffer, len: usize, bits: u32) {
    for chunk in ctx.row_chunks(len, &[4], usize::MAX) {
        let range = BufferRange {
            buffer: buffer.clone(),
            offset: chunk.start as u64 * 4,
            size: chunk.len() as u64 * 4,
        };
        let params = Params {
            len: chunk.len() as u32,
            bits,
        };
        ctx.dispatch(
            &FILL,
            &params,
            &[range],
            ctx.grid((chunk.len() as u32).div_ceil(256)),
        );
    }
}
