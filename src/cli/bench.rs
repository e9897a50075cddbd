//! `unshuffle bench ...`: every benchmark, its report as a table or JSON.

use super::{print_report, progress, CliResult};
use unshuffle::bench::{chains, fuzz, kernels, perception, register, render, train};
use unshuffle::model::ModelConfig;
use unshuffle::Device;

#[derive(clap::Subcommand)]
pub enum Bench {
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
    /// Chain-steps per second of the sampler (transformer + step kernel) for 64, 1024 and 8192
    /// chains, small and paper configs, with the share of time in each part.
    Chains {
        /// Total chains (repeatable); default 64, 1024, 8192.
        #[arg(long = "chains")]
        chains: Vec<usize>,
        /// Time each case over at least this many seconds of steps.
        #[arg(long, default_value_t = 2.0)]
        min_seconds: f64,
        /// small or paper (repeatable); default both.
        #[arg(long = "config")]
        configs: Vec<String>,
        /// Every token real (as PyTorch's script times); implied by --against-pytorch.
        #[arg(long)]
        unpadded: bool,
        /// Runs the PyTorch script with this Python after each case, on unpadded scenes, and
        /// prints both forward-pass rates and their ratio.
        #[arg(long, value_name = "PYTHON")]
        against_pytorch: Option<std::path::PathBuf>,
        /// The PyTorch script.
        #[arg(long, default_value = "../shared/bench/pytorch_chains.py")]
        pytorch_script: std::path::PathBuf,
        /// PyTorch's device: cpu or cuda.
        #[arg(long, default_value = "cpu")]
        pytorch_device: String,
        /// Times each case's transformer and PyTorch this many times in turn; medians, and the
        /// range of the ratio.
        #[arg(long, default_value_t = 1, value_parser = clap::value_parser!(u64).range(1..=20))]
        rounds: u64,
        #[arg(long)]
        json: bool,
    },
    /// Perception: fusion and differencing points/s over whole episodes, EM point-iterations/s
    /// for batches of scenes.
    Perception {
        /// Episodes to time differencing over (the median is reported).
        #[arg(long, default_value_t = 3)]
        episodes: usize,
        /// EM batch sizes in scenes (repeatable); default 1, 64, 1024.
        #[arg(long = "scenes")]
        scenes: Vec<usize>,
        #[arg(long)]
        json: bool,
    },
    /// Camera pose registration: seconds an episode and pose error before and after, at clean
    /// poses and at 1 cm / 1 degree and 2 cm / 2 degrees of pose noise.
    Register {
        /// Validation episodes to register at each noise (the median time is reported).
        #[arg(long, default_value_t = 3)]
        episodes: usize,
        /// Gaussian noise added to the frames' depth, metres.
        #[arg(long, default_value_t = 0.0)]
        depth_noise: f64,
        /// Each frame's depth first becomes the median of the window of this radius around it,
        /// pixels, as rule v3 does under depth noise (0: none; at most 3).
        #[arg(long, default_value_t = 0)]
        median: usize,
        #[arg(long)]
        json: bool,
    },
    /// The renderer: rays per second over whole exploration trajectories of validation episodes.
    Render {
        /// Episodes to render (both stages, the whole trajectory each).
        #[arg(long, default_value_t = 4)]
        episodes: usize,
        #[arg(long, default_value_t = 224)]
        resolution: u32,
        #[arg(long)]
        json: bool,
    },
    /// One training step (forward, backward, Adam) on the native backend: ms, GFLOP/s, % peak.
    Train {
        /// small or paper (repeatable); default small.
        #[arg(long = "config")]
        configs: Vec<String>,
        #[arg(long, default_value_t = 64)]
        batch: usize,
        #[arg(long, default_value_t = 3.0)]
        min_seconds: f64,
        #[arg(long)]
        json: bool,
    },
    /// Fuzzing of every reader (npy, safetensors, episode.json, token sets, frames): mutations
    /// of a valid file each, counting panics (0 expected) and the share that still reads.
    Fuzz {
        /// Mutations per reader.
        #[arg(long, default_value_t = 100_000)]
        cases: usize,
        /// The seed (a seed and a case number replay a mutation); default from the clock.
        #[arg(long)]
        seed: Option<u64>,
        /// Only this case (with --seed: the replay of one mutation; a panic keeps its input).
        #[arg(long)]
        case: Option<usize>,
        /// Only these readers (repeatable), e.g. `--reader safetensors`.
        #[arg(long = "reader")]
        readers: Vec<String>,
        /// The shipped data directory, whose episodes and token set are mutated.
        #[arg(long, default_value = "data")]
        data: std::path::PathBuf,
        #[arg(long)]
        json: bool,
    },
}

/// `default` where the repeatable option was not given.
fn or_default<T>(given: Vec<T>, default: Vec<T>) -> Vec<T> {
    if given.is_empty() {
        default
    } else {
        given
    }
}

/// Bench arguments in their domains: durations finite and positive, counts 1 to 2^20.
fn check(what: &Bench) -> CliResult {
    let named = |name: &'static str, v: &[usize]| v.iter().map(move |&n| (name, n)).collect();
    let (seconds, counts): (f64, Vec<(&str, usize)>) = match what {
        Bench::Kernels {
            min_seconds,
            batches,
            ..
        } => (*min_seconds, named("--batch", batches)),
        Bench::Chains {
            min_seconds,
            chains,
            ..
        } => (*min_seconds, named("--chains", chains)),
        Bench::Perception {
            episodes, scenes, ..
        } => (
            1.0,
            [named("--episodes", &[*episodes]), named("--scenes", scenes)].concat(),
        ),
        Bench::Register { episodes, .. } => (1.0, named("--episodes", &[*episodes])),
        Bench::Render {
            episodes,
            resolution,
            ..
        } => {
            let max = unshuffle::scene::camera::MAX_RESOLUTION;
            if !(1..=max).contains(resolution) {
                return Err(format!("--resolution {resolution}: 1 to {max}").into());
            }
            (1.0, named("--episodes", &[*episodes]))
        }
        Bench::Train {
            min_seconds, batch, ..
        } => (*min_seconds, named("--batch", &[*batch])),
        Bench::Fuzz { cases, .. } => {
            if !(1..=10_000_000).contains(cases) {
                return Err(format!("--cases {cases}: 1 to 10000000").into());
            }
            return Ok(());
        }
    };
    if !(seconds.is_finite() && seconds > 0.0 && seconds <= 3600.0) {
        return Err(format!("--min-seconds {seconds}: more than 0, at most 3600").into());
    }
    if let Some((name, n)) = counts.iter().find(|(_, n)| *n == 0 || *n > 1 << 20) {
        return Err(format!("{name} {n}: 1 to {}", 1 << 20).into());
    }
    Ok(())
}

/// Runs a benchmark; `open` opens the device (the fuzzer needs none).
pub fn bench(open: &dyn Fn() -> unshuffle::Result<Device>, what: Bench) -> CliResult {
    check(&what)?;
    match what {
        Bench::Kernels {
            batches,
            min_seconds,
            ops,
            json,
        } => {
            let opts = kernels::Options {
                batches: (!batches.is_empty()).then_some(batches),
                min_seconds,
                ops,
                ..kernels::Options::default()
            };
            let report = kernels::run(&open()?, &opts)?;
            print_report(json, &report, report.to_table())
        }
        Bench::Chains {
            chains: counts,
            min_seconds,
            configs,
            unpadded,
            against_pytorch,
            pytorch_script,
            pytorch_device,
            rounds,
            json,
        } => {
            let opts = chains::Options {
                chains: {
                    // Each count once, in the order given.
                    let mut counts = or_default(counts, vec![64, 1024, 8192]);
                    let mut seen = std::collections::HashSet::new();
                    counts.retain(|&c| seen.insert(c));
                    counts
                },
                min_seconds,
                configs: if configs.is_empty() {
                    chains::Options::default().configs
                } else {
                    configs
                        .iter()
                        .map(|c| Ok((c.clone(), ModelConfig::preset(c)?)))
                        .collect::<unshuffle::Result<_>>()?
                },
                unpadded: unpadded || against_pytorch.is_some(),
                pytorch: against_pytorch.map(|python| chains::PyTorch {
                    python,
                    script: pytorch_script,
                    device: pytorch_device,
                }),
                rounds: rounds as usize,
                ..chains::Options::default()
            };
            let report = chains::run(&open()?, &opts)?;
            print_report(json, &report, report.to_table())
        }
        Bench::Perception {
            episodes,
            scenes,
            json,
        } => {
            let scenes = or_default(scenes, vec![1, 64, 1024]);
            let report = perception::run(&open()?, episodes, &scenes)?;
            print_report(json, &report, report.to_table())
        }
        Bench::Register {
            episodes,
            depth_noise,
            median,
            json,
        } => {
            if !(depth_noise.is_finite() && (0.0..=1.0).contains(&depth_noise)) {
                return Err(format!("--depth-noise {depth_noise}: 0 to 1 m").into());
            }
            let report = register::run(episodes, depth_noise, median)?;
            print_report(json, &report, report.to_table())
        }
        Bench::Render {
            episodes,
            resolution,
            json,
        } => {
            let report = render::run(episodes, resolution);
            print_report(json, &report, report.to_table())
        }
        Bench::Train {
            configs,
            batch,
            min_seconds,
            json,
        } => {
            let names = or_default(configs, vec!["small".to_string()]);
            let presets = names
                .iter()
                .map(|n| Ok((n.as_str(), ModelConfig::preset(n)?)))
                .collect::<Result<Vec<_>, unshuffle::Error>>()?;
            let report = train::run(&presets, batch, min_seconds)?;
            print_report(json, &report, report.to_table())
        }
        Bench::Fuzz {
            cases,
            case,
            seed,
            readers,
            data,
            json,
        } => {
            let cases = case.map_or(0..cases, |c| c..c + 1);
            run_fuzz(cases, seed, &readers, &data, json)
        }
    }
}

fn run_fuzz(
    cases: std::ops::Range<usize>,
    seed: Option<u64>,
    readers: &[String],
    data: &std::path::Path,
    json: bool,
) -> CliResult {
    for sub in ["episodes", "tokens"] {
        if !data.join(sub).is_dir() {
            return Err(format!(
                "--data {}: no {sub}/ in it (the shipped data directory, `data` in the repository)",
                data.display()
            )
            .into());
        }
    }
    let targets: Vec<&fuzz::Target> = fuzz::TARGETS
        .iter()
        .filter(|t| readers.is_empty() || readers.iter().any(|r| r == t.name))
        .collect();
    if let Some(r) = readers
        .iter()
        .find(|r| !fuzz::TARGETS.iter().any(|t| t.name == r.as_str()))
    {
        let names: Vec<&str> = fuzz::TARGETS.iter().map(|t| t.name).collect();
        return Err(format!("--reader {r}: not one of {}", names.join(", ")).into());
    }
    let seed = seed.unwrap_or_else(|| {
        std::time::SystemTime::now()
            .duration_since(std::time::UNIX_EPOCH)
            .map_or(0, |d| d.as_nanos() as u64)
    });
    let bar = progress((cases.len() * targets.len()) as u64, "mutations");
    // Panics are counted, not printed one by one (the first's input is kept).
    let hook = std::panic::take_hook();
    std::panic::set_hook(Box::new(|_| {}));
    let outcomes = targets
        .iter()
        .map(|t| fuzz::run(t, data, cases.clone(), seed, &mut || bar.inc(1)))
        .collect::<Result<Vec<_>, _>>();
    std::panic::set_hook(hook);
    let outcomes = outcomes?;
    bar.finish_and_clear();
    let report = serde_json::json!({ "seed": seed, "readers": outcomes });
    print_report(json, &report, fuzz::to_table(seed, &outcomes))?;
    let panics: usize = outcomes.iter().map(|o| o.panics).sum();
    if panics > 0 {
        return Err(format!("{panics} mutations panicked (seed {seed})").into());
    }
    Ok(())
}
