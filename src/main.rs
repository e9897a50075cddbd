//! The `unshuffle` command line: a thin layer over the library, one module of `cli/` per
//! command family.

mod cli;

use clap::{Parser, Subcommand};
use cli::{bench, data, eval, info, model, perceive, plan, results, view, CliResult};
use std::process::ExitCode;
use unshuffle::{BackendKind, Device};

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
// Parsed once per process: the size of the largest variant (eval's arguments) costs nothing.
#[allow(clippy::large_enum_variant)]
enum Command {
    /// Backends and adapters found on this machine.
    Info(info::InfoArgs),
    /// The bridge schedule (SPEC section 7): m_t, var_t and the sampler's step list.
    Schedule(info::ScheduleArgs),
    /// Randomly initialised weights (PyTorch's default initialisation scheme).
    Init(model::InitArgs),
    /// The network output eps_theta [B,Nq,10] for a token batch at integer step t.
    Eps(model::EpsArgs),
    /// Runs the bridge sampler on a token batch: C chains per episode, S steps.
    Sample(model::SampleArgs),
    /// Trains eps_theta on a token data set (Algorithm 1) on the native backend.
    Train(model::TrainArgs),
    /// Generates a split of the synthetic rearrangement benchmark: one directory per episode
    /// with its episode.json (frames are rendered on demand from it).
    Gen(data::GenArgs),
    /// Draws an episode's room from above: receptacles, objects, the moved objects' goal
    /// (green) and shuffled (red) poses with arrows to where they belong.
    Show(data::ShowArgs),
    /// Writes an episode stage's fused point cloud as binary PLY (frames read from the
    /// episode directory, or rendered from its episode.json).
    ExportPly(data::ExportPlyArgs),
    /// Perception: fuses, differences and clusters each episode's two stages, fits their
    /// Gaussian mixtures in batches and writes the token data set of SPEC sections 5 and 9.
    Perceive(perceive::PerceiveArgs),
    /// Batched EM on a directory of points.npy [P,3] f32, scene.npy [P] u32 (sorted),
    /// labels.npy [P] u32 (initial component within its scene).
    FitGmm(perceive::FitGmmArgs),
    /// Rearranges every episode with each method and prints the RoomR metrics table.
    Eval(eval::EvalArgs),
    /// Plans from two recorded walkthroughs (depth, rgb and camera poses of each stage, and
    /// the intrinsics): plan.json with the moves and openness actions, no simulator needed.
    Plan(plan::PlanArgs),
    /// One self-contained HTML page of an episode's perception and plans in 3D (a simulator
    /// episode, an `eval --dump` row or a recording), drawn with WebGL2, no network needed.
    View(view::ViewArgs),
    /// The main job: `eval` on the shipped test subset (data/episodes) with the shipped models.
    Run(eval::RunArgs),
    /// The table of a run split over episode ranges: `eval --skip/--limit --dump` shards merged.
    Merge(results::MergeArgs),
    /// Benchmarks.
    Bench {
        #[command(subcommand)]
        what: bench::Bench,
    },
}

fn main() -> ExitCode {
    unshuffle::backend::keep_freed_memory();
    match run(Cli::parse()) {
        Ok(()) => ExitCode::SUCCESS,
        Err(e) => {
            eprintln!("error: {e}");
            ExitCode::FAILURE
        }
    }
}

fn run(cli: Cli) -> CliResult {
    let open = || Device::open(cli.backend, cli.adapter.as_deref());
    match cli.command {
        Command::Info(a) => info::info(cli.backend, cli.adapter.as_deref(), a),
        Command::Schedule(a) => info::schedule(a),
        Command::Init(a) => model::init(a),
        Command::Eps(a) => model::eps(&open()?, a),
        Command::Sample(a) => model::sample(&open()?, a),
        Command::Train(a) => model::train_model(a),
        Command::Gen(a) => data::gen(a),
        Command::Show(a) => data::show(a),
        Command::ExportPly(a) => data::export_ply(a),
        Command::Perceive(a) => perceive::run_perceive(&open()?, a),
        Command::FitGmm(a) => perceive::fit_gmm(&open()?, a),
        Command::Eval(a) => eval::eval(&open()?, &a),
        Command::Plan(a) => plan::plan(&open()?, a),
        Command::View(a) => view::view(&open()?, a),
        Command::Run(a) => eval::run(&open()?, a),
        Command::Merge(a) => results::merge(a),
        Command::Bench { what } => bench::bench(&open, what),
    }
}
