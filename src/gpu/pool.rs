//! A pool of storage buffers that leases and reuses intermediates.
//!
//! Buffers are bucketed by their exact size (rounded up to 256 bytes): a model's forward pass asks
//! for the same shapes every step, so exact buckets reuse everything after the first step without
//! the up-to-2x waste of power-of-two classes.
//!
//! A buffer goes back to its bucket as soon as its last [`PooledBuffer`] handle drops, even if
//! commands that use it are still recorded and not yet submitted. That is safe because every write
//! to a pool buffer is either a recorded command (executed in recording order) or a
//! `queue.write_buffer`, which [`super::GpuContext`] only issues after submitting what was recorded.

use std::collections::HashMap;
use std::sync::{Arc, Mutex};

/// Usage of every pooled buffer: bound as storage, filled by copies and uploads, read back by copies.
const USAGE: wgpu::BufferUsages = wgpu::BufferUsages::STORAGE
    .union(wgpu::BufferUsages::COPY_SRC)
    .union(wgpu::BufferUsages::COPY_DST);

/// Smallest buffer the pool hands out: bindings of size 0 are invalid.
const MIN_SIZE: u64 = 256;

#[derive(Default, Debug, Clone, Copy)]
pub struct PoolStats {
    /// Buffers created by the device.
    pub created: u64,
    /// Leases served from a bucket instead of a new allocation.
    pub reused: u64,
    /// Bytes held by the pool, leased or free.
    pub bytes: u64,
}

pub struct BufferPool {
    device: wgpu::Device,
    failure: Arc<Mutex<Option<String>>>,
    free: Mutex<HashMap<u64, Vec<wgpu::Buffer>>>,
    stats: Mutex<PoolStats>,
}

/// A leased buffer; dropping the last handle returns it to the pool.
pub struct PooledBuffer {
    buffer: wgpu::Buffer,
    pool: Arc<BufferPool>,
}

impl PooledBuffer {
    pub fn buffer(&self) -> &wgpu::Buffer {
        &self.buffer
    }
}

impl Drop for PooledBuffer {
    fn drop(&mut self) {
        let mut free = self.pool.free.lock().expect("buffer pool lock");
        free.entry(self.buffer.size())
            .or_default()
            .push(self.buffer.clone());
    }
}

impl BufferPool {
    /// A pool on `device`; a failed allocation is recorded in `failure` (see `GpuContext`).
    pub(super) fn new(device: wgpu::Device, failure: Arc<Mutex<Option<String>>>) -> Arc<Self> {
        Arc::new(Self {
            device,
            failure,
            free: Mutex::new(HashMap::new()),
            stats: Mutex::new(PoolStats::default()),
        })
    }

    /// Leases a buffer of at least `bytes` bytes; its contents are whatever its last user left.
    pub fn lease(self: &Arc<Self>, bytes: u64) -> PooledBuffer {
        let size = bytes.max(MIN_SIZE).next_multiple_of(256);
        let reused = self
            .free
            .lock()
            .expect("buffer pool lock")
            .get_mut(&size)
            .and_then(Vec::pop);
        let mut stats = self.stats.lock().expect("buffer pool stats lock");
        let buffer = match reused {
            Some(buffer) => {
                stats.reused += 1;
                buffer
            }
            None => {
                stats.created += 1;
                stats.bytes += size;
                let what = || format!("allocating a buffer of {size} bytes");
                super::scoped(&self.device, &self.failure, what, || {
                    self.device.create_buffer(&wgpu::BufferDescriptor {
                        label: Some("unshuffle.pool"),
                        size,
                        usage: USAGE,
                        mapped_at_creation: false,
                    })
                })
            }
        };
        PooledBuffer {
            buffer,
            pool: Arc::clone(self),
        }
    }

    pub fn stats(&self) -> PoolStats {
        *self.stats.lock().expect("buffer pool stats lock")
    }

    /// Frees every buffer not currently leased.
    pub fn trim(&self) {
        let mut free = self.free.lock().expect("buffer pool lock");
        let mut stats = self.stats.lock().expect("buffer pool stats lock");
        for (size, buffers) in free.drain() {
            stats.bytes -= size * buffers.len() as u64;
        }
    }
}
