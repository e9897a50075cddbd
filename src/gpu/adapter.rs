//! Adapter discovery: what wgpu finds on this machine, and the error that says how to get
//! the software adapter when it finds none.

/// Which kind of adapter to open.
#[derive(Clone, Debug, PartialEq, Eq)]
pub enum AdapterChoice {
    /// A hardware adapter (discrete preferred over integrated), optionally the first whose name
    /// contains the given text (case-insensitive).
    Hardware { name: Option<String> },
    /// The software rasteriser (Mesa lavapipe on Linux).
    Software,
}

/// What the engine reports of an adapter in `unshuffle info`.
#[derive(Clone, Debug, serde::Serialize)]
pub struct AdapterSummary {
    pub name: String,
    pub device_type: String,
    pub backend: String,
    pub driver: String,
    pub driver_info: String,
    pub max_storage_buffer_binding_size: u64,
    pub max_buffer_size: u64,
    pub max_compute_workgroup_storage_size: u32,
    pub max_compute_invocations_per_workgroup: u32,
    pub max_compute_workgroups_per_dimension: u32,
    pub timestamp_query: bool,
    pub shader_f16: bool,
    pub subgroup: bool,
}

impl AdapterSummary {
    pub(super) fn of(adapter: &wgpu::Adapter) -> Self {
        let info = adapter.get_info();
        let limits = adapter.limits();
        let features = adapter.features();
        Self {
            name: info.name,
            device_type: format!("{:?}", info.device_type),
            backend: format!("{:?}", info.backend),
            driver: info.driver,
            driver_info: info.driver_info,
            max_storage_buffer_binding_size: limits.max_storage_buffer_binding_size,
            max_buffer_size: limits.max_buffer_size,
            max_compute_workgroup_storage_size: limits.max_compute_workgroup_storage_size,
            max_compute_invocations_per_workgroup: limits.max_compute_invocations_per_workgroup,
            max_compute_workgroups_per_dimension: limits.max_compute_workgroups_per_dimension,
            timestamp_query: features.contains(wgpu::Features::TIMESTAMP_QUERY),
            shader_f16: features.contains(wgpu::Features::SHADER_F16),
            subgroup: features.contains(wgpu::Features::SUBGROUP),
        }
    }

    pub fn is_software(&self) -> bool {
        self.device_type == "Cpu"
    }
}

pub(super) fn instance() -> wgpu::Instance {
    wgpu::Instance::new(wgpu::InstanceDescriptor::new_without_display_handle())
}

/// Every adapter wgpu finds on this machine.
pub fn enumerate_adapters() -> Vec<AdapterSummary> {
    pollster::block_on(instance().enumerate_adapters(wgpu::Backends::all()))
        .iter()
        .map(AdapterSummary::of)
        .collect()
}

pub(super) const INSTALL_HINT: &str = "On Debian/Ubuntu the software adapter is Mesa lavapipe: \
    `apt-get install mesa-vulkan-drivers libvulkan1`; a hardware adapter needs the vendor's Vulkan \
    driver (or Metal / DX12)";

pub(super) fn describe(found: &[AdapterSummary]) -> String {
    if found.is_empty() {
        "no adapter found at all".to_string()
    } else {
        let names: Vec<String> = found
            .iter()
            .map(|a| format!("{} ({}, {})", a.name, a.device_type, a.backend))
            .collect();
        format!("found {}", names.join("; "))
    }
}
