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

use adapter::{describe, instance, INSTALL_HINT};
pub use adapter::{enumerate_adapters, AdapterChoice, AdapterSummary};
pub use chunks::row_chunks;
pub use kernel::{Access, Kernel, Shader};
pub use pool::{BufferPool, PoolStats, PooledBuffer};

use crate::error::{Error, Result};
use kernel::{CachedPipeline, PipelineCache};
use std::sync::atomic::{AtomicBool, AtomicU64, Ordering};
use std::sync::{Arc, Mutex};

/// One recorded command.
enum Command {
    Dispatch {
        pipeline: Arc<CachedPipeline>,
        uniform_offset: u32,
        uniform_size: u64,
        buffers: Vec<BufferRange>,
        groups: [u32; 3],
    },
    Copy {
        src: wgpu::Buffer,
        src_offset: u64,
        dst: wgpu::Buffer,
        dst_offset: u64,
        size: u64,
    },
    Clear {
        buffer: wgpu::Buffer,
        size: u64,
    },
}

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

#[derive(Default)]
struct Recording {
    commands: Vec<Command>,
    /// Parameters of every dispatch, each at a multiple of the uniform offset alignment.
    uniforms: Vec<u8>,
}

/// Timestamp query resources, present when the adapter supports TIMESTAMP_QUERY.
struct Timer {
    queries: wgpu::QuerySet,
    resolve: wgpu::Buffer,
    readback: wgpu::Buffer,
    period_ns: f64,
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
        let pool = BufferPool::new(device.clone());
        Ok(Self {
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

    /// Records `kernel` with uniform parameters `params` over `buffers` (bindings 1..).
    pub fn dispatch<P: bytemuck::Pod>(
        &self,
        kernel: &Kernel,
        params: &P,
        buffers: &[BufferRange],
        groups: [u32; 3],
    ) {
        assert_eq!(
            buffers.len(),
            kernel.bindings.len(),
            "{}: wrong number of buffers",
            kernel.label()
        );
        if groups.contains(&0) {
            return;
        }
        let pipeline = self.pipelines.get(&self.device, kernel);
        let bytes = bytemuck::bytes_of(params);
        // The Rust twin of the shader's uniform struct is mirrored by hand: a field added on
        // one side only would shift every later one.
        assert_eq!(
            bytes.len() as u64,
            pipeline.uniform_size,
            "{}: the host's parameters are {} bytes, the shader's uniform struct {}",
            kernel.label(),
            bytes.len(),
            pipeline.uniform_size
        );
        let align = self.limits.min_uniform_buffer_offset_alignment as usize;
        {
            let mut rec = self.recording.lock().expect("recording lock");
            let offset = rec.uniforms.len().next_multiple_of(align);
            rec.uniforms.resize(offset, 0);
            rec.uniforms.extend_from_slice(bytes);
            // A uniform binding must hold at least 16 bytes.
            let uniform_size = bytes.len().next_multiple_of(16) as u64;
            rec.uniforms.resize(offset + uniform_size as usize, 0);
            rec.commands.push(Command::Dispatch {
                pipeline,
                uniform_offset: offset as u32,
                uniform_size,
                buffers: buffers.to_vec(),
                groups,
            });
        }
        if self.sync_each_dispatch {
            self.submit();
            self.wait();
        }
    }

    /// Records a buffer-to-buffer copy.
    pub fn copy(&self, src: &BufferRange, dst: &BufferRange) {
        assert_eq!(src.size, dst.size, "copy of unequal ranges");
        self.recording
            .lock()
            .expect("recording lock")
            .commands
            .push(Command::Copy {
                src: src.buffer.clone(),
                src_offset: src.offset,
                dst: dst.buffer.clone(),
                dst_offset: dst.offset,
                size: src.size,
            });
    }

    /// Records zero-filling the first `size` bytes of `buffer`.
    pub fn clear(&self, buffer: &wgpu::Buffer, size: u64) {
        self.recording
            .lock()
            .expect("recording lock")
            .commands
            .push(Command::Clear {
                buffer: buffer.clone(),
                size: size.next_multiple_of(4),
            });
    }

    /// Number of commands recorded and not yet submitted.
    pub fn pending(&self) -> usize {
        self.recording
            .lock()
            .expect("recording lock")
            .commands
            .len()
    }

    /// Submits everything recorded as one command buffer.
    pub fn submit(&self) {
        self.submit_inner(false);
    }

    /// Submits everything recorded and waits for it; returns the GPU time between the start of
    /// the first compute pass and the end of the last, from timestamp queries where the adapter
    /// has them, else `None`.
    pub fn submit_timed(&self) -> Option<f64> {
        let timed = self.submit_inner(true);
        self.wait();
        if !timed {
            return None;
        }
        let timer = self.timer.as_ref()?;
        let ticks = self.read_mapped(&timer.readback, 16);
        let ticks: &[u64] = bytemuck::cast_slice(&ticks);
        Some(ticks[1].saturating_sub(ticks[0]) as f64 * timer.period_ns * 1e-9)
    }

    /// Blocks until every submitted command has finished.
    pub fn wait(&self) {
        self.device
            .poll(wgpu::PollType::wait_indefinitely())
            .expect("device lost while waiting for the GPU");
    }

    fn submit_inner(&self, timed: bool) -> bool {
        let mut recording = self.recording.lock().expect("recording lock");
        self.encode_and_submit(&mut recording, timed)
    }

    /// Encodes the recording into one command buffer and submits it; returns whether timestamps
    /// were written. The caller holds the recording lock throughout: the uniform arena is one
    /// buffer, and its write must stay next to the submission that reads it.
    fn encode_and_submit(&self, recording: &mut Recording, timed: bool) -> bool {
        let Recording { commands, uniforms } = std::mem::take(recording);
        if commands.is_empty() {
            return false;
        }
        let uniform_buffer = self.uniform_arena(&uniforms);
        let mut encoder = self
            .device
            .create_command_encoder(&wgpu::CommandEncoderDescriptor {
                label: Some("unshuffle.recording"),
            });
        let timer = self.timer.as_ref().filter(|_| timed);
        let passes = count_passes(&commands);
        let mut pass_index = 0;
        let mut i = 0;
        while i < commands.len() {
            match &commands[i] {
                Command::Copy {
                    src,
                    src_offset,
                    dst,
                    dst_offset,
                    size,
                } => {
                    encoder.copy_buffer_to_buffer(src, *src_offset, dst, *dst_offset, *size);
                    i += 1;
                }
                Command::Clear { buffer, size } => {
                    encoder.clear_buffer(buffer, 0, Some(*size));
                    i += 1;
                }
                Command::Dispatch { .. } => {
                    let timestamp_writes = timer.map(|t| wgpu::ComputePassTimestampWrites {
                        query_set: &t.queries,
                        beginning_of_pass_write_index: (pass_index == 0).then_some(0),
                        end_of_pass_write_index: (pass_index + 1 == passes).then_some(1),
                    });
                    let mut pass = encoder.begin_compute_pass(&wgpu::ComputePassDescriptor {
                        label: Some("unshuffle.pass"),
                        timestamp_writes,
                    });
                    while let Some(Command::Dispatch {
                        pipeline,
                        uniform_offset,
                        uniform_size,
                        buffers,
                        groups,
                    }) = commands.get(i)
                    {
                        let uniform = uniform_buffer.as_ref().expect("uniform arena");
                        let bind_group = self.bind_group(pipeline, uniform, *uniform_size, buffers);
                        pass.set_pipeline(&pipeline.pipeline);
                        pass.set_bind_group(0, &bind_group, &[*uniform_offset]);
                        pass.dispatch_workgroups(groups[0], groups[1], groups[2]);
                        i += 1;
                    }
                    pass_index += 1;
                }
            }
        }
        if let Some(t) = timer {
            encoder.resolve_query_set(&t.queries, 0..2, &t.resolve, 0);
            encoder.copy_buffer_to_buffer(&t.resolve, 0, &t.readback, 0, 16);
        }
        self.queue.submit([encoder.finish()]);
        timer.is_some()
    }

    fn bind_group(
        &self,
        pipeline: &CachedPipeline,
        uniform: &wgpu::Buffer,
        uniform_size: u64,
        buffers: &[BufferRange],
    ) -> wgpu::BindGroup {
        let mut entries = vec![wgpu::BindGroupEntry {
            binding: 0,
            resource: wgpu::BindingResource::Buffer(wgpu::BufferBinding {
                buffer: uniform,
                offset: 0,
                size: wgpu::BufferSize::new(uniform_size),
            }),
        }];
        entries.extend(
            buffers
                .iter()
                .enumerate()
                .map(|(i, b)| wgpu::BindGroupEntry {
                    binding: i as u32 + 1,
                    resource: wgpu::BindingResource::Buffer(wgpu::BufferBinding {
                        buffer: &b.buffer,
                        offset: b.offset,
                        size: wgpu::BufferSize::new(b.size),
                    }),
                }),
        );
        self.device.create_bind_group(&wgpu::BindGroupDescriptor {
            label: Some(&pipeline.label),
            layout: &pipeline.layout,
            entries: &entries,
        })
    }

    /// Writes the recording's parameters into the uniform buffer, growing it when needed. The
    /// write is ordered after earlier submissions and before the one being built.
    fn uniform_arena(&self, uniforms: &[u8]) -> Option<wgpu::Buffer> {
        if uniforms.is_empty() {
            return None;
        }
        let mut slot = self.uniform_buffer.lock().expect("uniform buffer lock");
        let needed = uniforms.len() as u64;
        if slot.as_ref().is_none_or(|b| b.size() < needed) {
            *slot = Some(self.device.create_buffer(&wgpu::BufferDescriptor {
                label: Some("unshuffle.uniforms"),
                size: needed.next_power_of_two().max(4096),
                usage: wgpu::BufferUsages::UNIFORM | wgpu::BufferUsages::COPY_DST,
                mapped_at_creation: false,
            }));
        }
        let buffer = slot.clone().expect("uniform buffer");
        self.queue.write_buffer(&buffer, 0, uniforms);
        Some(buffer)
    }

    /// Copies `range` back to the host after submitting everything recorded.
    pub fn read(&self, range: &BufferRange) -> Vec<u8> {
        let staging = self.device.create_buffer(&wgpu::BufferDescriptor {
            label: Some("unshuffle.readback"),
            size: range.size.next_multiple_of(4),
            usage: wgpu::BufferUsages::MAP_READ | wgpu::BufferUsages::COPY_DST,
            mapped_at_creation: false,
        });
        self.copy(
            range,
            &BufferRange {
                buffer: staging.clone(),
                offset: 0,
                size: range.size,
            },
        );
        self.submit();
        self.read_mapped(&staging, range.size)
    }

    fn read_mapped(&self, buffer: &wgpu::Buffer, size: u64) -> Vec<u8> {
        let slice = buffer.slice(..size);
        let (tx, rx) = std::sync::mpsc::channel();
        slice.map_async(wgpu::MapMode::Read, move |r| {
            let _ = tx.send(r);
        });
        self.wait();
        rx.recv()
            .expect("map callback dropped")
            .expect("mapping a readback buffer failed");
        let bytes = slice
            .get_mapped_range()
            .expect("mapped range of a readback buffer")
            .to_vec();
        buffer.unmap();
        bytes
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

fn count_passes(commands: &[Command]) -> usize {
    let mut passes = 0;
    let mut in_pass = false;
    for c in commands {
        let is_dispatch = matches!(c, Command::Dispatch { .. });
        if is_dispatch && !in_pass {
            passes += 1;
        }
        in_pass = is_dispatch;
    }
    passes
}
