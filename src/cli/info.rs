//! `unshuffle info` (backends and adapters) and `unshuffle schedule` (the bridge coefficients).

use super::CliResult;
use unshuffle::bridge::{MtType, Schedule, ScheduleConfig};
use unshuffle::{gpu, BackendKind, Device};

#[derive(clap::Args)]
pub struct InfoArgs {
    #[arg(long)]
    json: bool,
}

#[derive(clap::Args)]
pub struct ScheduleArgs {
    #[arg(long, default_value_t = 1000)]
    timesteps: usize,
    #[arg(long, default_value_t = 200)]
    sample_steps: usize,
    #[arg(long, value_enum, default_value_t = MtType::Linear)]
    mt: MtType,
    #[arg(long, default_value_t = 1.0)]
    max_var: f64,
    /// Print JSON ({"m", "var", "steps"}) instead of a summary.
    #[arg(long)]
    json: bool,
}

pub fn schedule(a: ScheduleArgs) -> CliResult {
    let config = ScheduleConfig {
        timesteps: a.timesteps,
        mt: a.mt,
        max_var: a.max_var,
    };
    let schedule = Schedule::new(config)?;
    let steps = schedule.sample_steps(a.sample_steps)?;
    let (m, var) = (schedule.m_f32(), schedule.var_f32());
    if a.json {
        // A struct, not json!(): serde_json then prints each f32 in its shortest form.
        #[derive(serde::Serialize)]
        struct Out<'a> {
            m: &'a [f32],
            var: &'a [f32],
            steps: &'a [usize],
        }
        let out = Out {
            m: &m,
            var: &var,
            steps: &steps,
        };
        println!("{}", serde_json::to_string(&out)?);
    } else {
        let t = config.timesteps;
        println!(
            "T = {t}, {:?}, max_var {}: m_0 = {}, m_(T-1) = {}, max var = {}",
            config.mt,
            config.max_var,
            m[0],
            m[t - 1],
            var.iter().cloned().fold(0.0f32, f32::max)
        );
        println!("{} sampling steps: {steps:?}", steps.len());
    }
    Ok(())
}

pub fn info(kind: BackendKind, adapter: Option<&str>, a: InfoArgs) -> CliResult {
    let adapters = gpu::enumerate_adapters();
    let selected = Device::open(kind, adapter).map(|d| d.describe());
    let cpu_threads = rayon::current_num_threads();
    if a.json {
        let value = serde_json::json!({
            "adapters": adapters,
            "cpu": { "threads": cpu_threads },
            "requested": kind.to_string(),
            "selected": selected.as_ref().map_err(|e| e.to_string()),
        });
        println!("{}", serde_json::to_string_pretty(&value)?);
        return Ok(());
    }
    println!("cpu: native backend, {cpu_threads} threads");
    if adapters.is_empty() {
        println!("wgpu adapters: none");
    }
    for a in &adapters {
        println!(
            "wgpu adapter: {} [{} {}] driver {} {}\n  max storage binding {} MiB, max buffer {} MiB, workgroup memory {} KiB, \
             {} invocations/workgroup, {} workgroups/dim; timestamps {}, f16 {}, subgroups {}",
            a.name,
            a.backend,
            a.device_type,
            a.driver,
            a.driver_info,
            a.max_storage_buffer_binding_size >> 20,
            a.max_buffer_size >> 20,
            a.max_compute_workgroup_storage_size >> 10,
            a.max_compute_invocations_per_workgroup,
            a.max_compute_workgroups_per_dimension,
            a.timestamp_query,
            a.shader_f16,
            a.subgroup
        );
    }
    match selected {
        Ok(d) => println!("--backend {kind}: {d}"),
        Err(e) => println!("--backend {kind}: {e}"),
    }
    Ok(())
}
