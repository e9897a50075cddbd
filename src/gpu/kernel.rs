//! Kernel descriptions and the pipeline cache.
//!
//! Every kernel binds its parameters as a uniform at binding 0 (with a dynamic offset into the
//! recording's uniform arena) and its tensors as storage buffers at bindings 1.., in the order of
//! [`Kernel::bindings`].

use std::collections::HashMap;
use std::sync::{Arc, Mutex};

/// A WGSL program: one kernel family, possibly prefixed by shared helper files.
pub struct Shader {
    /// Name used in labels and as the cache key.
    pub name: &'static str,
    /// The whole program text as compiled (helper files concatenated in front).
    pub source: &'static str,
}

/// How a kernel uses one storage binding.
#[derive(Clone, Copy, Debug, PartialEq, Eq)]
pub enum Access {
    Read,
    ReadWrite,
}

/// One entry point of a [`Shader`] with its binding layout.
pub struct Kernel {
    pub shader: &'static Shader,
    pub entry: &'static str,
    /// Storage bindings 1..=n.
    pub bindings: &'static [Access],
}

impl Kernel {
    pub fn label(&self) -> String {
        format!("{}::{}", self.shader.name, self.entry)
    }
}

pub(crate) struct CachedPipeline {
    pub pipeline: wgpu::ComputePipeline,
    pub layout: wgpu::BindGroupLayout,
    pub label: String,
    /// Bytes of the shader's uniform struct (binding 0), as naga lays it out: the size the
    /// host's parameter struct must have.
    pub uniform_size: u64,
}

impl Shader {
    /// The size of the program's uniform struct at group 0, binding 0, by naga's layout rules
    /// (what the host's `#[repr(C)]` twin must match), or why there is none.
    pub fn uniform_size(&self) -> Result<u64, String> {
        let module = naga::front::wgsl::parse_str(self.source)
            .map_err(|e| format!("{}: {}", self.name, e.emit_to_string(self.source)))?;
        let mut layouter = naga::proc::Layouter::default();
        layouter
            .update(module.to_ctx())
            .map_err(|e| format!("{}: layout: {e}", self.name))?;
        let binding0 = |b: &Option<naga::ResourceBinding>| {
            b.as_ref().is_some_and(|b| b.group == 0 && b.binding == 0)
        };
        let uniforms: Vec<_> = module
            .global_variables
            .iter()
            .filter(|(_, g)| g.space == naga::AddressSpace::Uniform && binding0(&g.binding))
            .collect();
        match uniforms[..] {
            [(_, g)] => Ok(layouter[g.ty].size as u64),
            _ => Err(format!(
                "{}: {} uniforms at group 0, binding 0 (expected one)",
                self.name,
                uniforms.len()
            )),
        }
    }
}

/// Pipelines and shader modules, keyed by shader name and entry point.
#[derive(Default)]
pub(crate) struct PipelineCache {
    modules: Mutex<HashMap<&'static str, wgpu::ShaderModule>>,
    pipelines: Mutex<HashMap<(&'static str, &'static str), Arc<CachedPipeline>>>,
}

impl PipelineCache {
    /// The kernel's pipeline, created on first use inside error scopes: a shader or layout
    /// that the device refuses is recorded in `failure` with the kernel's name.
    pub fn get(
        &self,
        device: &wgpu::Device,
        kernel: &Kernel,
        failure: &Mutex<Option<String>>,
    ) -> Arc<CachedPipeline> {
        let key = (kernel.shader.name, kernel.entry);
        if let Some(p) = self
            .pipelines
            .lock()
            .expect("pipeline cache lock")
            .get(&key)
        {
            return Arc::clone(p);
        }
        let what = || format!("creating the pipeline of {}", kernel.label());
        let (pipeline, layout) =
            super::scoped(device, failure, what, || self.create(device, kernel));
        let label = kernel.label();
        let uniform_size = kernel
            .shader
            .uniform_size()
            .unwrap_or_else(|e| panic!("{label}: {e}"));
        let cached = Arc::new(CachedPipeline {
            pipeline,
            layout,
            label,
            uniform_size,
        });
        self.pipelines
            .lock()
            .expect("pipeline cache lock")
            .insert(key, Arc::clone(&cached));
        cached
    }

    /// The shader module (cached per shader), bind group layout and pipeline of `kernel`.
    fn create(
        &self,
        device: &wgpu::Device,
        kernel: &Kernel,
    ) -> (wgpu::ComputePipeline, wgpu::BindGroupLayout) {
        let module = self
            .modules
            .lock()
            .expect("shader module cache lock")
            .entry(kernel.shader.name)
            .or_insert_with(|| {
                device.create_shader_module(wgpu::ShaderModuleDescriptor {
                    label: Some(kernel.shader.name),
                    source: wgpu::ShaderSource::Wgsl(kernel.shader.source.into()),
                })
            })
            .clone();
        let label = kernel.label();
        let mut entries = vec![wgpu::BindGroupLayoutEntry {
            binding: 0,
            visibility: wgpu::ShaderStages::COMPUTE,
            ty: wgpu::BindingType::Buffer {
                ty: wgpu::BufferBindingType::Uniform,
                has_dynamic_offset: true,
                min_binding_size: None,
            },
            count: None,
        }];
        entries.extend(kernel.bindings.iter().enumerate().map(|(i, access)| {
            wgpu::BindGroupLayoutEntry {
                binding: i as u32 + 1,
                visibility: wgpu::ShaderStages::COMPUTE,
                ty: wgpu::BindingType::Buffer {
                    ty: wgpu::BufferBindingType::Storage {
                        read_only: *access == Access::Read,
                    },
                    has_dynamic_offset: false,
                    min_binding_size: None,
                },
                count: None,
            }
        }));
        let layout = device.create_bind_group_layout(&wgpu::BindGroupLayoutDescriptor {
            label: Some(&label),
            entries: &entries,
        });
        let pipeline_layout = device.create_pipeline_layout(&wgpu::PipelineLayoutDescriptor {
            label: Some(&label),
            bind_group_layouts: &[Some(&layout)],
            immediate_size: 0,
        });
        let pipeline = device.create_compute_pipeline(&wgpu::ComputePipelineDescriptor {
            label: Some(&label),
            layout: Some(&pipeline_layout),
            module: &module,
            entry_point: Some(kernel.entry),
            compilation_options: wgpu::PipelineCompilationOptions::default(),
            cache: None,
        });
        (pipeline, layout)
    }
}
