//! The recorder: dispatches, copies and clears are recorded, then encoded into one command
//! buffer (compute passes merged, parameters in one uniform arena with dynamic offsets, optional
//! timestamps) at a submit or a readback.

use super::kernel::{CachedPipeline, Kernel};
use super::{BufferRange, GpuContext};
use crate::error::{Error, Result};
use std::sync::Arc;

/// One recorded command.
pub(super) enum Command {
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

#[derive(Default)]
pub(super) struct Recording {
    pub(super) commands: Vec<Command>,
    /// Parameters of every dispatch, each at a multiple of the uniform offset alignment.
    pub(super) uniforms: Vec<u8>,
}

/// Timestamp query resources, present when the adapter supports TIMESTAMP_QUERY.
pub(super) struct Timer {
    pub(super) queries: wgpu::QuerySet,
    pub(super) resolve: wgpu::Buffer,
    pub(super) readback: wgpu::Buffer,
    pub(super) period_ns: f64,
}

impl GpuContext {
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
        let pipeline = self.pipelines.get(&self.device, kernel, &self.failure);
        let bytes = bytemuck::bytes_of(params);
        // The Rust twin of the shader's uniform struct is mirrored by hand: a field added on
        // one side only changes the size (a swap of two fields of one size would not: the
        // check is of sizes).
        assert_eq!(
            bytes.len() as u64,
            pipeline.uniform_size,
            "{}: the host's parameters are {} bytes, the shader's uniform struct {}",
            kernel.label(),
            bytes.len(),
            pipeline.uniform_size
        );
        if groups.contains(&0) {
            return;
        }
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
        let ticks = self.read_mapped(&timer.readback, 16).ok()?;
        let ticks: &[u64] = bytemuck::cast_slice(&ticks);
        Some(ticks[1].saturating_sub(ticks[0]) as f64 * timer.period_ns * 1e-9)
    }

    /// Blocks until every submitted command has finished (a failure is kept for the next
    /// readback to report).
    pub fn wait(&self) {
        if let Err(e) = self.device.poll(wgpu::PollType::wait_indefinitely()) {
            self.fail(format!("waiting for the GPU failed: {e}"));
        }
    }

    fn fail(&self, msg: String) {
        super::keep_first(&self.failure, msg);
    }

    /// The device's first failure as an error, with what to do about it.
    fn failed(&self) -> Result<()> {
        match self.failure.lock().expect("failure lock").as_ref() {
            None => Ok(()),
            Some(msg) => Err(Error::Gpu(format!(
                "{} failed: {msg}. Run again with UNSHUFFLE_GPU_SYNC=1 to find the op, \
                 or with --backend cpu",
                self.summary().name
            ))),
        }
    }

    /// Makes the next readback fail as a lost device's would (tests of the error path).
    pub fn inject_map_failure(&self) {
        self.fail_next_map
            .store(true, std::sync::atomic::Ordering::Relaxed);
    }

    fn submit_inner(&self, timed: bool) -> bool {
        let mut recording = self.recording.lock().expect("recording lock");
        self.encode_and_submit(&mut recording, timed)
    }

    /// Encodes the recording into one command buffer and submits it; returns whether timestamps
    /// were written. The caller holds the recording lock throughout: the uniform arena is one
    /// buffer, and its write must stay next to the submission that reads it.
    pub(super) fn encode_and_submit(&self, recording: &mut Recording, timed: bool) -> bool {
        let Recording { commands, uniforms } = std::mem::take(recording);
        if commands.is_empty() {
            return false;
        }
        let what = || format!("a submission of {}", describe(&commands));
        super::scoped(&self.device, &self.failure, what, || {
            self.encode(&commands, &uniforms, timed)
        });
        self.timer.is_some() && timed
    }

    /// Encodes `commands` (parameters in `uniforms`) into one command buffer and submits it.
    fn encode(&self, commands: &[Command], uniforms: &[u8], timed: bool) {
        let uniform_buffer = self.uniform_arena(uniforms);
        let mut encoder = self
            .device
            .create_command_encoder(&wgpu::CommandEncoderDescriptor {
                label: Some("unshuffle.recording"),
            });
        let timer = self.timer.as_ref().filter(|_| timed);
        let passes = count_passes(commands);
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

    /// Copies `range` back to the host after submitting everything recorded; an error when
    /// the device failed since it opened.
    pub fn read(&self, range: &BufferRange) -> Result<Vec<u8>> {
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

    fn read_mapped(&self, buffer: &wgpu::Buffer, size: u64) -> Result<Vec<u8>> {
        let slice = buffer.slice(..size);
        let (tx, rx) = std::sync::mpsc::channel();
        slice.map_async(wgpu::MapMode::Read, move |r| {
            let _ = tx.send(r);
        });
        self.wait();
        let mapped = match rx.recv() {
            Ok(Ok(())) => Ok(()),
            Ok(Err(e)) => Err(format!("mapping a readback buffer failed: {e}")),
            Err(_) => Err("the readback's map never completed".to_string()),
        };
        let injected = self
            .fail_next_map
            .swap(false, std::sync::atomic::Ordering::Relaxed);
        if injected {
            self.fail("mapping a readback buffer failed (injected fault)".into());
        } else if let Err(msg) = mapped {
            self.fail(msg);
        }
        self.failed()?;
        let bytes = slice
            .get_mapped_range()
            .map_err(|e| Error::Gpu(format!("the mapped range of a readback: {e}")))?
            .to_vec();
        buffer.unmap();
        Ok(bytes)
    }
}

/// The kernels of a recording, for an error message: `N commands: a, b, c, ...` (each once).
fn describe(commands: &[Command]) -> String {
    let mut kernels: Vec<&str> = Vec::new();
    for c in commands {
        if let Command::Dispatch { pipeline, .. } = c {
            if !kernels.contains(&pipeline.label.as_str()) {
                kernels.push(&pipeline.label);
            }
        }
    }
    if kernels.is_empty() {
        return format!("{} copies and clears", commands.len());
    }
    let shown = kernels.len().min(8);
    let more = if kernels.len() > shown { ", ..." } else { "" };
    format!(
        "{} commands (kernels {}{more})",
        commands.len(),
        kernels[..shown].join(", ")
    )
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
