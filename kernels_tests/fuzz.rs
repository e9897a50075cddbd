//! Bounded fuzzing of every reader, in process: thousands of mutations of a valid file each
//! (bit flips, truncations, overwritten spans, duplicated spans, and extreme numbers written
//! into text and headers), every one of which must end in `Ok` or a clear error, never a panic
//! or an abort. Seeded like every test (`UNSHUFFLE_TEST_SEED` replays a run); `FUZZ_CASES`
//! sets the cases per reader (default 10 000).

use crate::common::*;
use rand::{rngs::StdRng, Rng};
use std::path::{Path, PathBuf};
use unshuffle::io::npy;
use unshuffle::model::{ModelConfig, Weights};
use unshuffle::sim::episode::Episode;
use unshuffle::sim::frames::StageFrames;
use unshuffle::tokens::TokenDataset;

fn cases() -> usize {
    std::env::var("FUZZ_CASES")
        .ok()
        .and_then(|v| v.parse().ok())
        .unwrap_or(10_000)
}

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

/// One mutation of `bytes`.
fn mutate(rng: &mut StdRng, bytes: &[u8]) -> Vec<u8> {
    let mut b = bytes.to_vec();
    let n = b.len().max(1);
    match rng.random_range(0..6) {
        0 => {
            for _ in 0..rng.random_range(1..=8) {
                let i = rng.random_range(0..n).min(b.len().saturating_sub(1));
                if let Some(x) = b.get_mut(i) {
                    *x ^= 1 << rng.random_range(0..8);
                }
            }
        }
        1 => b.truncate(rng.random_range(0..n)),
        2 => {
            let i = rng.random_range(0..n).min(b.len());
            let len = rng.random_range(1..=32).min(b.len() - i);
            for x in &mut b[i..][..len] {
                *x = rng.random();
            }
        }
        3 => {
            let i = rng.random_range(0..n).min(b.len());
            let len = rng.random_range(1..=64).min(b.len() - i);
            let span = b[i..i + len].to_vec();
            b.splice(i..i, span);
        }
        _ => {
            // An extreme number in place of a run of digits (headers and JSON are text).
            let digits: Vec<usize> = (0..b.len()).filter(|&i| b[i].is_ascii_digit()).collect();
            if let Some(&start) = digits.get(rng.random_range(0..digits.len().max(1))) {
                let end = (start..b.len())
                    .find(|&i| !b[i].is_ascii_digit() && b[i] != b'.' && b[i] != b'e')
                    .unwrap_or(b.len());
                let with = EXTREMES[rng.random_range(0..EXTREMES.len())].as_bytes();
                b.splice(start..end, with.iter().copied());
            }
        }
    }
    b
}

/// Writes `cases()` mutations of `file` (inside `dir`) and reads `dir` back with `read` each
/// time; fails on the first panic, naming the case.
fn fuzz(name: &str, dir: &Path, file: &str, read: impl Fn(&Path) -> bool) {
    let (mut rng, seed) = rng(&format!("fuzz {name}"));
    let path = dir.join(file);
    let original = std::fs::read(&path).unwrap();
    assert!(read(dir), "{name}: the unmutated input must read");
    let (mut ok, n) = (0, cases());
    for case in 0..n {
        let bytes = mutate(&mut rng, &original);
        std::fs::write(&path, &bytes).unwrap();
        match std::panic::catch_unwind(std::panic::AssertUnwindSafe(|| read(dir))) {
            Ok(true) => ok += 1,
            Ok(false) => {}
            Err(_) => {
                let keep = std::env::temp_dir().join(format!("unshuffle-fuzz-{name}-{case}"));
                std::fs::write(&keep, &bytes).unwrap();
                panic!(
                    "{name}: case {case} (seed {seed}) panicked; its input is {}",
                    keep.display()
                );
            }
        }
    }
    std::fs::write(&path, &original).unwrap();
    eprintln!("{name}: {n} mutations, {ok} still read, the rest refused with an error");
}

fn scratch(name: &str) -> PathBuf {
    let dir = std::env::temp_dir().join(format!("unshuffle-fuzz-{name}-{}", std::process::id()));
    let _ = std::fs::remove_dir_all(&dir);
    std::fs::create_dir_all(&dir).unwrap();
    dir
}

fn shipped() -> PathBuf {
    PathBuf::from(env!("CARGO_MANIFEST_DIR")).join("data")
}

#[test]
fn npy_files() {
    let dir = scratch("npy");
    npy::write(&dir.join("a.npy"), &[3, 5, 2], &[0.5f32; 30]).unwrap();
    fuzz("npy f32", &dir, "a.npy", |d| {
        npy::read_f32(&d.join("a.npy"), 3).is_ok()
    });
    npy::write(&dir.join("b.npy"), &[4, 6], &[7u32; 24]).unwrap();
    fuzz("npy u32", &dir, "b.npy", |d| {
        npy::read::<u32>(&d.join("b.npy"), 2).is_ok()
    });
    std::fs::remove_dir_all(&dir).unwrap();
}

#[test]
fn weights_files() {
    let dir = scratch("weights");
    let config = ModelConfig {
        d: 8,
        heads: 2,
        layers: 1,
        ..ModelConfig::small()
    };
    Weights::init(config, 1)
        .unwrap()
        .save(&dir.join("w.safetensors"))
        .unwrap();
    fuzz("safetensors", &dir, "w.safetensors", |d| {
        Weights::load(&d.join("w.safetensors")).is_ok()
    });
    std::fs::remove_dir_all(&dir).unwrap();
}

#[test]
fn episode_files() {
    let dir = scratch("episode");
    let src = Episode::list(&shipped().join("episodes")).unwrap()[0].join("episode.json");
    std::fs::copy(src, dir.join("episode.json")).unwrap();
    // Reading validates; the episode's rooms and frames are then built from it, so what
    // passes must be usable: its scene is built and its first frame rendered small.
    fuzz(
        "episode.json",
        &dir,
        "episode.json",
        |d| match Episode::read(d) {
            Ok(e) => {
                let _ = unshuffle::sim::render::stage_scene(
                    &e,
                    unshuffle::sim::episode::Stage::Unshuffle,
                );
                true
            }
            Err(_) => false,
        },
    );
    std::fs::remove_dir_all(&dir).unwrap();
}

#[test]
fn token_sets() {
    let dir = scratch("tokens");
    for entry in std::fs::read_dir(shipped().join("tokens")).unwrap() {
        let p = entry.unwrap().path();
        std::fs::copy(&p, dir.join(p.file_name().unwrap())).unwrap();
    }
    for file in ["meta.json", "query.npy", "query_mask.npy", "points.npy"] {
        fuzz(&format!("tokens {file}"), &dir, file, |d| {
            TokenDataset::read(d).is_ok()
        });
    }
    std::fs::remove_dir_all(&dir).unwrap();
}

#[test]
fn frame_files() {
    let dir = scratch("frames");
    let e = Episode::read(&Episode::list(&shipped().join("episodes")).unwrap()[0]).unwrap();
    let mut small = e.clone();
    small.intrinsics = unshuffle::sim::episode::Intrinsics::with_fov(16, 12, 90.0);
    small.observation.frames_per_stage = 2;
    let frames = unshuffle::sim::frames::render_stage(
        &small,
        unshuffle::sim::episode::Stage::Walkthrough,
        0.0,
    );
    frames.write(&dir).unwrap();
    for file in ["poses.npy", "depth.npy"] {
        fuzz(&format!("frames {file}"), &dir, file, |d| {
            StageFrames::read(d).is_ok()
        });
    }
    std::fs::remove_dir_all(&dir).unwrap();
}
