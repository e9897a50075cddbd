//! GPU host plumbing shared by every stage: adapter discovery, device and queue, the pipeline
//! cache, the buffer pool, the command recorder (many dispatches, one submit) and readback.
//!
//! Kernels are recorded, not run: [`GpuContext::dispatch`] appends to the current recording and
//! nothing reaches the GPU until [`GpuContext::submit`] or a readback. A whole forward pass (or a
//! whole sampling loop) therefore becomes one command buffer. Set `UNSHUFFLE_GPU_SYNC=1` to submit
//! and wait after every dispatch instead, which pins a GPU fault to the op that caused it.

mod adapter;
mod chunks;
mod kernel;
mod pool;
mod recorder;

use adapter::{describe, instance, INSTALL_HINT};
pub use adapter::{enumerate_adapters, AdapterChoice, AdapterSummary};
pub use chunks::row_chunks;
pub use kernel::{Access, Kernel, Shader};
pub use pool::{BufferPool, PoolStats, PooledBuffer};

use crate::error::{Error, Result};
use kernel::PipelineCache;
use recorder::{Recording, Timer};
use std::sync::atomic::{AtomicBool, AtomicU64, Ordering};
use std::sync::{Arc, Mutex};

/// A byte range of a buffer as a kernel binds it.
#[derive(Clone, Debug)]
pub struct BufferRange {
    pub buffer: wgpu::Buffer,
    pub offset: u64,
    pub size: u64,
}

impl BufferRange {
    pub fn whole(buffer: &wgpu::Buffer, size: u64) -> Self {
        Self {
            buffer: buffer.clone(),
            offset: 0,
            size: size.max(4),
        }
    }
}

/// The device, the queue and everything the stages share to run kernels on them.
pub struct GpuContext {
    device: wgpu::Device,
    queue: wgpu::Queue,
    summary: AdapterSummary,
    limits: wgpu::Limits,
    pipelines: PipelineCache,
    pool: Arc<BufferPool>,
    recording: Mutex<Recording>,
    uniform_buffer: Mutex<Option<wgpu::Buffer>>,
    timer: Option<Timer>,
    /// Binding size used for chunking; the adapter's limit unless a test lowers it.
    max_binding: AtomicU64,
    /// Fill every op output with NaN before the op writes it (tests).
    poison: AtomicBool,
    /// The first error the device reported outside a readback (a validation error, a lost
    /// device): every later readback returns it.
    failure: Arc<Mutex<Option<String>>>,
    /// Makes the next readback's map fail, as a lost device would (fault injection: lavapipe
    /// never loses a device).
    fail_next_map: AtomicBool,
    sync_each_dispatch: bool,
}

impl GpuContext {
    /// Opens the adapter `choice` asks for, or says what was found instead and what to install.
    pub fn open(choice: &AdapterChoice) -> Result<Self> {
        let instance = instance();
        let adapters = pollster::block_on(instance.enumerate_adapters(wgpu::Backends::all()));
        let summaries: Vec<AdapterSummary> = adapters.iter().map(AdapterSummary::of).collect();
        let backend_name = match choice {
            AdapterChoice::Hardware { .. } => "gpu",
            AdapterChoice::Software => "fallback",
        };
        let unavailable = |reason: String| Error::BackendUnavailable {
            backend: backend_name.to_string(),
            reason,
        };
        let rank = |t: wgpu::DeviceType| match t {
            wgpu::DeviceType::DiscreteGpu => 0,
            wgpu::DeviceType::IntegratedGpu => 1,
            wgpu::DeviceType::VirtualGpu => 2,
            wgpu::DeviceType::Other => 3,
            wgpu::DeviceType::Cpu => 4,
        };
        let mut candidates: Vec<&wgpu::Adapter> = adapters
            .iter()
            .filter(|a| {
                let info = a.get_info();
                match choice {
                    AdapterChoice::Software => info.device_type == wgpu::DeviceType::Cpu,
                    AdapterChoice::Hardware { name } => {
                        info.device_type != wgpu::DeviceType::Cpu
                            && name.as_ref().is_none_or(|n| {
                                info.name.to_lowercase().contains(&n.to_lowercase())
                            })
                    }
                }
            })
            .collect();
        candidates.sort_by_key(|a| rank(a.get_info().device_type));
        let adapter = match (candidates.first(), choice) {
            (Some(a), _) => *a,
            (None, AdapterChoice::Hardware { name: Some(n) }) => {
                return Err(unavailable(format!(
                    "no hardware adapter named like `{n}`; {}",
                    describe(&summaries)
                )))
            }
            (None, AdapterChoice::Hardware { name: None }) => {
                return Err(unavailable(format!(
                    "no hardware adapter; {}. {INSTALL_HINT}",
                    describe(&summaries)
                )))
            }
            (None, AdapterChoice::Software) => {
                return Err(unavailable(format!(
                    "no software adapter; {}. {INSTALL_HINT}",
                    describe(&summaries)
                )))
            }
        };
        Self::from_adapter(adapter)
    }

    fn from_adapter(adapter: &wgpu::Adapter) -> Result<Self> {
        let summary = AdapterSummary::of(adapter);
        let wanted = wgpu::Features::TIMESTAMP_QUERY;
        let features = adapter.features() & wanted;
        // Ask for everything the adapter offers: chunking follows its real binding limits.
        let limits = adapter.limits();
        let (device, queue) = pollster::block_on(adapter.request_device(&wgpu::DeviceDescriptor {
            label: Some("unshuffle"),
            required_features: features,
            required_limits: limits.clone(),
            experimental_features: wgpu::ExperimentalFeatures::disabled(),
            memory_hints: wgpu::MemoryHints::Performance,
            trace: wgpu::Trace::Off,
        }))
        .map_err(|e| Error::Gpu(format!("cannot open a device on {}: {e}", summary.name)))?;
        let timer = features
            .contains(wgpu::Features::TIMESTAMP_QUERY)
            .then(|| Timer {
                queries: device.create_query_set(&wgpu::QuerySetDescriptor {
                    label: Some("unshuffle.timer"),
                    ty: wgpu::QueryType::Timestamp,
                    count: 2,
                }),
                resolve: device.create_buffer(&wgpu::BufferDescriptor {
                    label: Some("unshuffle.timer.resolve"),
                    size: 16,
                    usage: wgpu::BufferUsages::QUERY_RESOLVE | wgpu::BufferUsages::COPY_SRC,
                    mapped_at_creation: false,
                }),
                readback: device.create_buffer(&wgpu::BufferDescriptor {
                    label: Some("unshuffle.timer.readback"),
                    size: 16,
                    usage: wgpu::BufferUsages::MAP_READ | wgpu::BufferUsages::COPY_DST,
                    mapped_at_creation: false,
                }),
                period_ns: queue.get_timestamp_period() as f64,
            });
        // wgpu's default handlers panic; a GPU fault becomes an error at the next readback.
        let failure: Arc<Mutex<Option<String>>> = Arc::default();
        let pool = BufferPool::new(device.clone(), Arc::clone(&failure));
        let on_error = Arc::clone(&failure);
        device.on_uncaptured_error(Arc::new(move |e| keep_first(&on_error, chain(&e))));
        let on_lost = Arc::clone(&failure);
        device.set_device_lost_callback(move |reason, msg| {
            keep_first(&on_lost, format!("the device was lost ({reason:?}): {msg}"))
        });
        Ok(Self {
            failure,
            fail_next_map: AtomicBool::new(false),
            max_binding: AtomicU64::new(limits.max_storage_buffer_binding_size),
            device,
            queue,
            summary,
            limits,
            pipelines: PipelineCache::default(),
            pool,
            recording: Mutex::new(Recording::default()),
            uniform_buffer: Mutex::new(None),
            timer,
            poison: AtomicBool::new(false),
            sync_each_dispatch: std::env::var("UNSHUFFLE_GPU_SYNC").is_ok_and(|v| v == "1"),
        })
    }

    pub fn summary(&self) -> &AdapterSummary {
        &self.summary
    }

    pub fn limits(&self) -> &wgpu::Limits {
        &self.limits
    }

    pub fn pool_stats(&self) -> PoolStats {
        self.pool.stats()
    }

    pub fn has_timestamps(&self) -> bool {
        self.timer.is_some()
    }

    /// The largest storage binding, in bytes, that ops chunk their inputs under.
    pub fn max_binding(&self) -> u64 {
        self.max_binding.load(Ordering::Relaxed)
    }

    /// Lowers the binding size ops chunk under (tests use it to exercise chunking on small data);
    /// it never rises above the adapter's limit.
    pub fn set_max_binding(&self, bytes: u64) {
        let bytes = bytes
            .min(self.limits.max_storage_buffer_binding_size)
            .max(self.storage_alignment());
        self.max_binding.store(bytes, Ordering::Relaxed);
    }

    /// Byte alignment of a storage binding's offset.
    pub fn storage_alignment(&self) -> u64 {
        self.limits.min_storage_buffer_offset_alignment as u64
    }

    pub fn set_poison(&self, on: bool) {
        self.poison.store(on, Ordering::Relaxed);
    }

    pub fn poison(&self) -> bool {
        self.poison.load(Ordering::Relaxed)
    }

    /// Leases a buffer from the pool; its contents are undefined.
    pub fn lease(&self, bytes: u64) -> PooledBuffer {
        self.pool.lease(bytes)
    }

    /// Leases a buffer and fills it with `data`. What was recorded before is submitted first, so
    /// the write can never overtake a recorded use of the buffer's previous contents.
    pub fn upload(&self, data: &[u8]) -> PooledBuffer {
        // Hold the recording lock from the submit to the write, so no other thread can record
        // a use of the leased buffer's old contents in between.
        let mut recording = self.recording.lock().expect("recording lock");
        self.encode_and_submit(&mut recording, false);
        let buffer = self.pool.lease(data.len() as u64);
        if !data.is_empty() {
            self.queue.write_buffer(buffer.buffer(), 0, data);
        }
        buffer
    }

    /// Splits `rows` rows into chunks whose every binding stays under the binding limit and starts
    /// at an aligned offset. `row_bytes` lists the bytes per row of each chunked binding.
    /// `max_rows` caps the rows of a chunk (for kernels whose grid grows with the rows).
    pub fn row_chunks(
        &self,
        rows: usize,
        row_bytes: &[u64],
        max_rows: usize,
    ) -> Vec<std::ops::Range<usize>> {
        row_chunks(
            rows,
            row_bytes,
            self.max_binding(),
            self.storage_alignment(),
            max_rows,
        )
    }

    /// A 2D grid of `n` workgroups under the per-dimension limit; kernels linearise
    /// `wid.x + wid.y * num_workgroups.x` and skip ids past `n`.
    pub fn grid(&self, n: u32) -> [u32; 3] {
        let max = self.limits.max_compute_workgroups_per_dimension.max(1);
        if n <= max {
            [n, 1, 1]
        } else {
            let y = n.div_ceil(max);
            [n.div_ceil(y), y, 1]
        }
    }
}

/// Records `msg` as the device's failure unless one is recorded already (the first is the
/// cause; later ones follow from it).
fn keep_first(failure: &Mutex<Option<String>>, msg: String) {
    failure.lock().expect("failure lock").get_or_insert(msg);
}

/// Runs `f` inside out-of-memory, validation and internal error scopes: an error it causes is recorded as
/// the device's failure, prefixed by `what` (the pipeline, allocation or submission), so the
/// next readback names the op instead of wgpu's uncaptured-error handler reporting it without
/// context. On native backends a scope's errors are known when it is popped.
fn scoped<T>(
    device: &wgpu::Device,
    failure: &Mutex<Option<String>>,
    what: impl FnOnce() -> String,
    f: impl FnOnce() -> T,
) -> T {
    let oom = device.push_error_scope(wgpu::ErrorFilter::OutOfMemory);
    let validation = device.push_error_scope(wgpu::ErrorFilter::Validation);
    // A backend's own shader compilation failure is an internal error.
    let internal = device.push_error_scope(wgpu::ErrorFilter::Internal);
    let out = f();
    // Scopes pop innermost first (another order is a wgpu panic).
    let errors = [internal, validation, oom].map(|scope| pollster::block_on(scope.pop()));
    if let Some(e) = errors.into_iter().flatten().next() {
        keep_first(failure, format!("{}: {}", what(), chain(&e)));
    }
    out
}

/// wgpu's error text on one line: its "Caused by:" tree joined by colons.
fn chain(e: &wgpu::Error) -> String {
    let text = e.to_string();
    let lines: Vec<&str> = text
        .lines()
        .map(str::trim)
        .filter(|l| !l.is_empty() && *l != "Caused by:")
        .collect();
    lines.join(": ")
}
