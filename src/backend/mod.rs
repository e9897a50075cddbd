//! Backend selection (SPEC section 2): `gpu`, `fallback`, `cpu`, and `auto`.

use crate::error::{Error, Result};
use crate::gpu::{AdapterChoice, GpuContext};
pub mod access;
pub mod memory;
pub mod tensor;

pub use access::{check_binding, device_range, device_rows, host};
pub use tensor::{Element, Tensor};

use crate::error::shape_err;
use crate::gpu::BufferRange;
use std::collections::HashMap;
use std::sync::atomic::{AtomicBool, Ordering};
use std::sync::{Arc, Mutex};
use tensor::{HostVec, Storage};

/// Asks the C allocator to keep freed memory for reuse rather than hand it back to the system:
/// glibc returns every freed block over its mmap threshold (and trims the heap top) at once, so
/// a training step that frees and allocates the same few megabyte-sized activations faults
/// every page in again and stalls both cores on TLB shootdowns (a fifth of a paper-config step
/// on the 2-core Xeon). Blocks up to 32 MiB, glibc's largest threshold, stay in the heap. A
/// no-op on other C libraries. Call it once, before threads start.
pub fn keep_freed_memory() {
    #[cfg(all(target_os = "linux", target_env = "gnu"))]
    // SAFETY: mallopt only changes the allocator's tuning parameters; it is called before any
    // other thread exists.
    unsafe {
        libc::mallopt(libc::M_MMAP_THRESHOLD, 32 << 20);
        libc::mallopt(libc::M_TRIM_THRESHOLD, i32::MAX);
    }
}

/// The backend a command asks for.
#[derive(
    Clone,
    Copy,
    Debug,
    PartialEq,
    Eq,
    Default,
    serde::Serialize,
    serde::Deserialize,
    clap::ValueEnum,
)]
#[serde(rename_all = "lowercase")]
pub enum BackendKind {
    /// `gpu` if a hardware adapter exists, else `cpu`; never the software adapter.
    #[default]
    Auto,
    /// wgpu on a hardware adapter.
    Gpu,
    /// The same WGSL kernels on the software adapter (Mesa lavapipe).
    Fallback,
    /// Native Rust on all cores.
    Cpu,
}

impl std::str::FromStr for BackendKind {
    type Err = Error;
    fn from_str(s: &str) -> Result<Self> {
        match s.to_ascii_lowercase().as_str() {
            "auto" => Ok(Self::Auto),
            "gpu" => Ok(Self::Gpu),
            "fallback" => Ok(Self::Fallback),
            "cpu" => Ok(Self::Cpu),
            _ => Err(Error::UnknownBackend(s.to_string())),
        }
    }
}

impl std::fmt::Display for BackendKind {
    fn fmt(&self, f: &mut std::fmt::Formatter<'_>) -> std::fmt::Result {
        f.write_str(match self {
            Self::Auto => "auto",
            Self::Gpu => "gpu",
            Self::Fallback => "fallback",
            Self::Cpu => "cpu",
        })
    }
}

/// The native backend. Its results do not depend on the number of threads: every output element
/// is computed by one thread in a fixed order.
#[derive(Default)]
pub struct CpuDevice {
    poison: AtomicBool,
    pool: Arc<HostPool>,
}

/// Reuses op output allocations by exact length: a large fresh allocation is mapped lazily and
/// pays a page fault per 4 KiB on first write, which costs more than the ops themselves.
#[derive(Default)]
pub struct HostPool {
    free: Mutex<HashMap<usize, Vec<Vec<u32>>>>,
}

/// Allocations below this many elements are not pooled (malloc serves them from its arenas).
const POOL_MIN_LEN: usize = 1 << 14;

impl HostPool {
    fn take<T: Element>(&self, n: usize) -> Option<Vec<T>> {
        let v = self
            .free
            .lock()
            .expect("host pool lock")
            .get_mut(&n)?
            .pop()?;
        Some(bytemuck::allocation::cast_vec(v))
    }

    pub(crate) fn give_back<T: Element>(&self, v: Vec<T>) {
        if v.len() >= POOL_MIN_LEN {
            let v: Vec<u32> = bytemuck::allocation::cast_vec(v);
            self.free
                .lock()
                .expect("host pool lock")
                .entry(v.len())
                .or_default()
                .push(v);
        }
    }
}

impl CpuDevice {
    /// An output buffer of `n` elements, reused from the pool where possible: its contents are
    /// undefined (NaN when poisoning is on), so ops write every element.
    pub(crate) fn alloc<T: Element>(&self, n: usize) -> Vec<T> {
        let poison = self.poison.load(Ordering::Relaxed);
        let nan: T = bytemuck::cast(0x7fc0_0000u32);
        match self.pool.take::<T>(n) {
            Some(mut v) => {
                if poison {
                    v.fill(nan);
                }
                v
            }
            None if poison => vec![nan; n],
            None => vec![T::zeroed(); n],
        }
    }

    /// Returns a scratch allocation to the pool.
    pub(crate) fn recycle<T: Element>(&self, v: Vec<T>) {
        self.pool.give_back(v)
    }

    /// Wraps an op's output so its allocation returns to the pool when the tensor drops.
    pub(crate) fn tensor(&self, shape: Vec<usize>, data: Vec<f32>) -> Tensor {
        Tensor::new(
            shape,
            Storage::Cpu(Arc::new(HostVec::new(data, Some(Arc::clone(&self.pool))))),
        )
    }
}

/// Where tensors live and ops run. Cloning shares the device.
#[derive(Clone)]
pub enum Device {
    Cpu(Arc<CpuDevice>),
    Gpu(Arc<GpuContext>),
}

impl Device {
    /// Opens the backend `kind` asks for; `adapter` picks a hardware adapter by name.
    pub fn open(kind: BackendKind, adapter: Option<&str>) -> Result<Self> {
        let hardware = || {
            GpuContext::open(&AdapterChoice::Hardware {
                name: adapter.map(str::to_string),
            })
        };
        match kind {
            BackendKind::Cpu => Ok(Self::cpu()),
            BackendKind::Gpu => Ok(Self::Gpu(Arc::new(hardware()?))),
            BackendKind::Fallback => Ok(Self::Gpu(Arc::new(GpuContext::open(
                &AdapterChoice::Software,
            )?))),
            BackendKind::Auto => match hardware() {
                Ok(ctx) => Ok(Self::Gpu(Arc::new(ctx))),
                // No hardware adapter at all: the native backend. A named adapter that is
                // missing, or one that exists and fails to open, is an error, not a switch.
                Err(Error::BackendUnavailable { .. }) if adapter.is_none() => Ok(Self::cpu()),
                Err(e) => Err(e),
            },
        }
    }

    pub fn cpu() -> Self {
        Self::Cpu(Arc::new(CpuDevice::default()))
    }

    /// `cpu`, `gpu` or `fallback`: the backend actually running.
    pub fn backend_name(&self) -> &'static str {
        match self {
            Self::Cpu(_) => "cpu",
            Self::Gpu(ctx) if ctx.summary().is_software() => "fallback",
            Self::Gpu(_) => "gpu",
        }
    }

    /// A human-readable description: the backend and, for wgpu, the adapter.
    pub fn describe(&self) -> String {
        match self {
            Self::Cpu(_) => format!("cpu (native, {} threads)", rayon::current_num_threads()),
            Self::Gpu(ctx) => {
                let s = ctx.summary();
                format!(
                    "{} ({}, {} {}, {})",
                    self.backend_name(),
                    s.name,
                    s.backend,
                    s.device_type,
                    s.driver_info
                )
            }
        }
    }

    pub fn gpu(&self) -> Option<&GpuContext> {
        match self {
            Self::Gpu(ctx) => Some(ctx),
            Self::Cpu(_) => None,
        }
    }

    /// Fills every op output with NaN before the op writes it, so an element an op fails to
    /// write shows up in tests.
    pub fn set_poison(&self, on: bool) {
        match self {
            Self::Cpu(c) => c.poison.store(on, Ordering::Relaxed),
            Self::Gpu(g) => g.set_poison(on),
        }
    }

    /// Submits recorded GPU work and waits for it (a no-op on `cpu`).
    pub fn synchronize(&self) {
        if let Self::Gpu(ctx) = self {
            ctx.submit();
            ctx.wait();
        }
    }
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
                    Storage::Cpu(Arc::new(HostVec::new(data, None))),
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
                })?;
                Ok(bytemuck::pod_collect_to_vec(&bytes))
            }
            (Storage::Gpu(_), Device::Cpu(_)) => Err(Error::WrongDevice {
                op: "to_vec",
                found: "gpu",
                expected: "cpu",
            }),
        }
    }
}
