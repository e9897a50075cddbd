//! Fuzzing of every reader, in process: mutations of a valid file each (bit flips,
//! truncations, overwritten and duplicated spans, and extreme numbers written into text and
//! headers), every one of which must end in `Ok` or a clear error, never a panic. The suite
//! runs 10^4 mutations a reader (`kernels_tests/fuzz.rs`); `unshuffle bench fuzz` runs as many
//! as asked, in release. Seeded: a seed and a case number replay a mutation exactly.

use crate::error::{Error, Result};
use crate::io::npy;
use crate::model::{ModelConfig, Weights};
use crate::plan::recorded::{read_intrinsics, read_openables};
use crate::scene::camera::Intrinsics;
use crate::scene::frames::Stage;
use crate::scene::frames::StageFrames;
use crate::sim::episode::Episode;
use crate::sim::frames::render_stage;
use crate::tokens::TokenDataset;
use serde::Serialize;
use std::path::{Path, PathBuf};

/// Numbers a careless or hostile writer puts where a size, an index or a value belongs.
const EXTREMES: &[&str] = &[
    "0",
    "-1",
    "1e308",
    "-1e308",
    "4294967296",
    "18446744073709551615",
    "4611686018427387904",
    "1e-320",
    "NaN",
    "null",
    "99999999999",
];

/// A reader under test: how its valid input is made, which file of it is mutated, and the
/// read (true when the mutated input still reads as data).
pub struct Target {
    pub name: &'static str,
    /// The file of the input directory that is mutated.
    pub file: &'static str,
    /// Writes the valid input into the directory (`data` is the shipped data directory).
    setup: fn(dir: &Path, data: &Path) -> Result<()>,
    read: fn(dir: &Path) -> bool,
}

/// Every reader of the project's files.
pub const TARGETS: &[Target] = &[
    Target {
        name: "npy f32",
        file: "a.npy",
        setup: |dir, _| npy::write(&dir.join("a.npy"), &[3, 5, 2], &[0.5f32; 30]),
        read: |dir| npy::read_f32(&dir.join("a.npy"), 3).is_ok(),
    },
    Target {
        name: "npy u32",
        file: "b.npy",
        setup: |dir, _| npy::write(&dir.join("b.npy"), &[4, 6], &[7u32; 24]),
        read: |dir| npy::read::<u32>(&dir.join("b.npy"), 2).is_ok(),
    },
    Target {
        name: "safetensors",
        file: "w.safetensors",
        setup: |dir, _| {
            let config = ModelConfig {
                d: 8,
                heads: 2,
                layers: 1,
                ..ModelConfig::small()
            };
            Weights::init(config, 1)?.save(&dir.join("w.safetensors"))
        },
        read: |dir| Weights::load(&dir.join("w.safetensors")).is_ok(),
    },
    Target {
        name: "episode.json",
        file: "episode.json",
        setup: |dir, data| {
            let src = first_episode(data)?.join("episode.json");
            copy(&src, &dir.join("episode.json"))
        },
        // What reads must be usable: its scene is built from it.
        read: |dir| match Episode::read(dir) {
            Ok(e) => {
                let _ = crate::sim::render::stage_scene(&e, Stage::Unshuffle);
                true
            }
            Err(_) => false,
        },
    },
    tokens("tokens meta.json", "meta.json"),
    tokens("tokens query.npy", "query.npy"),
    tokens("tokens query_mask.npy", "query_mask.npy"),
    tokens("tokens points.npy", "points.npy"),
    frames("frames poses.npy", "poses.npy"),
    frames("frames depth.npy", "depth.npy"),
    Target {
        name: "intrinsics.json",
        file: "intrinsics.json",
        setup: |dir, data| {
            let e = Episode::read(&first_episode(data)?)?;
            let text = serde_json::to_string(&e.intrinsics).expect("intrinsics serialise");
            crate::io::write_atomic(&dir.join("intrinsics.json"), text.as_bytes())
        },
        read: |dir| read_intrinsics(&dir.join("intrinsics.json")).is_ok(),
    },
    Target {
        name: "openables.json",
        file: "openables.json",
        setup: |dir, data| {
            let e = Episode::read(&first_episode(data)?)?;
            let text = serde_json::to_string(&e.room.openables).expect("openables serialise");
            crate::io::write_atomic(&dir.join("openables.json"), text.as_bytes())
        },
        // What reads must be usable: recognition measures points against the parts.
        read: |dir| match read_openables(&dir.join("openables.json")) {
            Ok(ops) => {
                for op in &ops {
                    for o in [0.0, 0.5, 1.0] {
                        let _ = op.outline_at(o);
                        for b in op.parts_at(o) {
                            let _ = b.distance([0.0, 1.0, 0.0]);
                        }
                    }
                }
                true
            }
            Err(_) => false,
        },
    },
];

const fn tokens(name: &'static str, file: &'static str) -> Target {
    Target {
        name,
        file,
        setup: |dir, data| {
            let set = data.join("tokens");
            let entries = std::fs::read_dir(&set).map_err(Error::io(&set))?;
            for entry in entries.flatten() {
                copy(&entry.path(), &dir.join(entry.file_name()))?;
            }
            Ok(())
        },
        read: |dir| TokenDataset::read(dir).is_ok(),
    }
}

const fn frames(name: &'static str, file: &'static str) -> Target {
    Target {
        name,
        file,
        // A small render of the first shipped episode: two frames of 16 x 12.
        setup: |dir, data| {
            let mut e = Episode::read(&first_episode(data)?)?;
            e.intrinsics = Intrinsics::with_fov(16, 12, 90.0);
            e.observation.frames_per_stage = 2;
            render_stage(&e, Stage::Walkthrough, 0.0).write(dir)
        },
        read: |dir| StageFrames::read(dir).is_ok(),
    }
}

fn first_episode(data: &Path) -> Result<PathBuf> {
    Ok(Episode::list(&data.join("episodes"))?.remove(0))
}

fn copy(from: &Path, to: &Path) -> Result<()> {
    std::fs::copy(from, to).map(drop).map_err(Error::io(from))
}

/// What one target's run found.
#[derive(Debug, Serialize)]
pub struct Outcome {
    pub target: &'static str,
    pub file: &'static str,
    pub cases: usize,
    /// Mutations that still read as data (the rest were refused with an error).
    pub read: usize,
    pub panics: usize,
    /// The first panicking case and where its input was kept.
    pub first_panic: Option<(usize, PathBuf)>,
    pub seconds: f64,
}

/// SplitMix64: a seeded stream for the mutations (a seed and a case replay one).
struct Mix(u64);

impl Mix {
    fn next(&mut self) -> u64 {
        self.0 = self.0.wrapping_add(0x9e37_79b9_7f4a_7c15);
        let mut z = self.0;
        z = (z ^ (z >> 30)).wrapping_mul(0xbf58_476d_1ce4_e5b9);
        z = (z ^ (z >> 27)).wrapping_mul(0x94d0_49bb_1331_11eb);
        z ^ (z >> 31)
    }

    /// Uniform in `0..n` (`n` > 0; the modulo bias is irrelevant here).
    fn below(&mut self, n: usize) -> usize {
        (self.next() % n as u64) as usize
    }
}

/// Mutation `case` of `bytes` under `seed`.
pub fn mutate(seed: u64, case: usize, bytes: &[u8]) -> Vec<u8> {
    let mut rng = Mix(seed ^ (case as u64).wrapping_mul(0xd6e8_feb8_6659_fd93));
    let mut b = bytes.to_vec();
    let n = b.len().max(1);
    match rng.below(6) {
        0 => {
            for _ in 0..1 + rng.below(8) {
                let i = rng.below(n);
                if let Some(x) = b.get_mut(i) {
                    *x ^= 1 << rng.below(8);
                }
            }
        }
        1 => b.truncate(rng.below(n)),
        2 => {
            let i = rng.below(n).min(b.len());
            let len = (1 + rng.below(32)).min(b.len() - i);
            for x in &mut b[i..][..len] {
                *x = rng.next() as u8;
            }
        }
        3 => {
            let i = rng.below(n).min(b.len());
            let len = (1 + rng.below(64)).min(b.len() - i);
            let span = b[i..i + len].to_vec();
            b.splice(i..i, span);
        }
        _ => {
            // An extreme number in place of a run of digits (headers and JSON are text).
            let digits: Vec<usize> = (0..b.len()).filter(|&i| b[i].is_ascii_digit()).collect();
            if !digits.is_empty() {
                let start = digits[rng.below(digits.len())];
                let end = (start..b.len())
                    .find(|&i| !b[i].is_ascii_digit() && b[i] != b'.' && b[i] != b'e')
                    .unwrap_or(b.len());
                let with = EXTREMES[rng.below(EXTREMES.len())].as_bytes();
                b.splice(start..end, with.iter().copied());
            }
        }
    }
    b
}

/// Runs mutations `cases` of `target`'s file in a scratch directory; `tick` is called after
/// each. A panicking case is counted and the first one's input kept in the temporary
/// directory (`unshuffle-fuzz-kept-NAME-SEED-CASE`) for replay. Panics are caught, but the
/// panic hook still prints them (a caller that wants quiet installs its own hook).
pub fn run(
    target: &Target,
    data: &Path,
    cases: std::ops::Range<usize>,
    seed: u64,
    tick: &mut dyn FnMut(),
) -> Result<Outcome> {
    let slug = target.name.replace([' ', '.'], "-");
    // A directory of its own, made afresh (never one that exists: a run in another PID
    // namespace sharing /tmp may have the same pid).
    let base = std::env::temp_dir();
    let dir = (0..)
        .map(|n| base.join(format!("unshuffle-fuzz-{slug}-{}-{n}", std::process::id())))
        .find_map(|d| match std::fs::create_dir(&d) {
            Ok(()) => Some(Ok(d)),
            Err(e) if e.kind() == std::io::ErrorKind::AlreadyExists => None,
            Err(e) => Some(Err(Error::io(&d)(e))),
        })
        .expect("an unused name")?;
    let result = run_in(target, &dir, data, cases, seed, tick);
    let _ = std::fs::remove_dir_all(&dir);
    result
}

fn run_in(
    target: &Target,
    dir: &Path,
    data: &Path,
    cases: std::ops::Range<usize>,
    seed: u64,
    tick: &mut dyn FnMut(),
) -> Result<Outcome> {
    (target.setup)(dir, data)?;
    let path = dir.join(target.file);
    let io = |source| Error::Io {
        path: path.clone(),
        source,
    };
    let original = std::fs::read(&path).map_err(io)?;
    if !(target.read)(dir) {
        return Err(Error::InvalidConfig(format!(
            "fuzz {}: the unmutated input does not read",
            target.name
        )));
    }
    let t0 = std::time::Instant::now();
    let mut outcome = Outcome {
        target: target.name,
        file: target.file,
        cases: cases.len(),
        read: 0,
        panics: 0,
        first_panic: None,
        seconds: 0.0,
    };
    for case in cases {
        let bytes = mutate(seed, case, &original);
        std::fs::write(&path, &bytes).map_err(io)?;
        match std::panic::catch_unwind(|| (target.read)(dir)) {
            Ok(read) => outcome.read += read as usize,
            Err(_) => {
                outcome.panics += 1;
                if outcome.first_panic.is_none() {
                    let slug = target.name.replace([' ', '.'], "-");
                    let keep = std::env::temp_dir()
                        .join(format!("unshuffle-fuzz-kept-{slug}-{seed}-{case}"));
                    // Never through a link or over a file that is there.
                    std::fs::File::create_new(&keep)
                        .and_then(|mut f| std::io::Write::write_all(&mut f, &bytes))
                        .map_err(Error::io(&keep))?;
                    outcome.first_panic = Some((case, keep));
                }
            }
        }
        tick();
    }
    outcome.seconds = t0.elapsed().as_secs_f64();
    Ok(outcome)
}

/// The outcomes of a run as a table.
pub fn to_table(seed: u64, outcomes: &[Outcome]) -> String {
    let rows: Vec<Vec<String>> = outcomes
        .iter()
        .map(|o| {
            vec![
                o.target.to_string(),
                o.cases.to_string(),
                format!("{:.0}%", 100.0 * o.read as f64 / o.cases.max(1) as f64),
                o.panics.to_string(),
                o.first_panic
                    .as_ref()
                    .map_or("-".into(), |(c, p)| format!("case {c}: {}", p.display())),
                format!("{:.1}", o.seconds),
            ]
        })
        .collect();
    format!(
        "seed {seed}; a mutation that does not read was refused with an error\n{}",
        super::table(
            &[
                "reader",
                "mutations",
                "still read",
                "panics",
                "first panic",
                "s"
            ],
            &rows
        )
    )
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn a_seed_and_a_case_replay_one_mutation() {
        let bytes: Vec<u8> = (0..200u8).collect();
        assert_eq!(mutate(7, 123, &bytes), mutate(7, 123, &bytes));
        let distinct: std::collections::HashSet<Vec<u8>> =
            (0..50).map(|c| mutate(7, c, &bytes)).collect();
        assert!(distinct.len() > 40);
    }
}
