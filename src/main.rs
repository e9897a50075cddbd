//! The `unshuffle` command line: a thin layer over the library.

use clap::{Parser, Subcommand};
use std::process::ExitCode;
use unshuffle::bench::kernels::{self, Options};
use unshuffle::bridge::{MtType, Schedule, ScheduleConfig};
use unshuffle::{gpu, BackendKind, Device};

#[derive(Parser)]
#[command(
    name = "unshuffle",
    version,
    about = "Visual room rearrangement by Brownian-bridge diffusion"
)]
struct Cli {
    /// Backend: auto (a hardware GPU if there is one, else cpu), gpu, fallback (software
    /// adapter), cpu (native).
    #[arg(long, global = true, env = "UNSHUFFLE_BACKEND", default_value = "auto")]
    backend: BackendKind,
    /// Pick the hardware adapter whose name contains this text.
    #[arg(long, global = true)]
    adapter: Option<String>,
    #[command(subcommand)]
    command: Command,
}

#[derive(Subcommand)]
enum Command {
    /// Backends and adapters found on this machine.
    Info {
        #[arg(long)]
        json: bool,
    },
    /// The bridge schedule (SPEC section 7): m_t, var_t and the sampler's step list.
    Schedule {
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
    },
    /// Benchmarks.
    Bench {
        #[command(subcommand)]
        what: Bench,
    },
}

#[derive(Subcommand)]
enum Bench {
    /// Every tensor op at the model's shapes: median time, GFLOP/s, GB/s, share of peak.
    Kernels {
        /// Scenes per batch (repeatable); default 64, 1024, 4096 (64 on the software adapter).
        #[arg(long = "batch")]
        batches: Vec<usize>,
        /// Measure each case for at least this many seconds.
        #[arg(long, default_value_t = 0.5)]
        min_seconds: f64,
        /// Only ops whose name contains this (repeatable), e.g. `--op linear`.
        #[arg(long = "op")]
        ops: Vec<String>,
        #[arg(long)]
        json: bool,
    },
}

fn main() -> ExitCode {
    let cli = Cli::parse();
    match run(cli) {
        Ok(()) => ExitCode::SUCCESS,
        Err(e) => {
            eprintln!("error: {e}");
            ExitCode::FAILURE
        }
    }
}

fn run(cli: Cli) -> Result<(), Box<dyn std::error::Error>> {
    match cli.command {
        Command::Info { json } => info(cli.backend, cli.adapter.as_deref(), json),
        Command::Schedule {
            timesteps,
            sample_steps,
            mt,
            max_var,
            json,
        } => {
            let schedule = Schedule::new(ScheduleConfig {
                timesteps,
                mt,
                max_var,
            })?;
            let steps = schedule.sample_steps(sample_steps)?;
            let (m, var) = (schedule.m_f32(), schedule.var_f32());
            if json {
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
                println!(
                    "T = {timesteps}, {mt:?}, max_var {max_var}: m_0 = {}, m_(T-1) = {}, max var = {}",
                    m[0],
                    m[timesteps - 1],
                    var.iter().cloned().fold(0.0f32, f32::max)
                );
                println!("{} sampling steps: {steps:?}", steps.len());
            }
            Ok(())
        }
        Command::Bench {
            what:
                Bench::Kernels {
                    batches,
                    min_seconds,
                    ops,
                    json,
                },
        } => {
            let dev = Device::open(cli.backend, cli.adapter.as_deref())?;
            let opts = Options {
                batches: (!batches.is_empty()).then_some(batches),
                min_seconds,
                ops,
                ..Options::default()
            };
            let report = kernels::run(&dev, &opts)?;
            if json {
                println!("{}", serde_json::to_string_pretty(&report)?);
            } else {
                println!("{}", report.to_table());
            }
            Ok(())
        }
    }
}

fn info(
    kind: BackendKind,
    adapter: Option<&str>,
    json: bool,
) -> Result<(), Box<dyn std::error::Error>> {
    let adapters = gpu::enumerate_adapters();
    let selected = Device::open(kind, adapter).map(|d| d.describe());
    let cpu_threads = rayon::current_num_threads();
    if json {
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
