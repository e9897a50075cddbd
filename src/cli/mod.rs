//! The command families of `unshuffle`: each module holds its commands' argument structs and
//! the functions that run them, a thin layer over the library.

pub mod bench;
pub mod data;
pub mod eval;
pub mod info;
pub mod model;
pub mod perceive;
pub mod plan;
pub mod results;
pub mod view;

use indicatif::{ProgressBar, ProgressStyle};

pub type CliResult = Result<(), Box<dyn std::error::Error>>;

/// `--force` of the commands that write a directory output (README, "What a writer may
/// replace").
#[derive(clap::Args, Clone, Copy, Debug)]
pub struct Replace {
    /// Let the output replace an unshuffle output of another kind (never files or directories
    /// unshuffle did not write).
    #[arg(long)]
    pub force: bool,
}

/// The sampler of a command that plans one scene (`plan`, `view`): SPEC's defaults, seed 0.
#[derive(clap::Args, Clone, Copy, Debug)]
pub struct SamplerArgs {
    #[arg(long, default_value_t = unshuffle::bridge::SamplerConfig::default().sample_steps)]
    pub sample_steps: usize,
    #[arg(long, default_value_t = unshuffle::bridge::SamplerConfig::default().chains)]
    pub chains: usize,
    #[arg(long, default_value_t = 0)]
    pub seed: u64,
}

impl SamplerArgs {
    pub fn config(&self) -> unshuffle::bridge::SamplerConfig {
        unshuffle::bridge::SamplerConfig {
            sample_steps: self.sample_steps,
            chains: self.chains,
            seed: self.seed,
            ..Default::default()
        }
    }
}

/// A progress bar on stderr with rate and ETA.
pub fn progress(len: u64, unit: &str) -> ProgressBar {
    let bar = ProgressBar::new(len);
    bar.set_style(
        ProgressStyle::with_template(&format!(
            "{{bar:40}} {{pos}}/{{len}} {unit} {{per_sec}} eta {{eta}}"
        ))
        .expect("progress template"),
    );
    bar
}

/// Prints a report as JSON or as its text table.
pub fn print_report<T: serde::Serialize>(json: bool, report: &T, table: String) -> CliResult {
    if json {
        println!("{}", serde_json::to_string_pretty(report)?);
    } else {
        println!("{table}");
    }
    Ok(())
}
