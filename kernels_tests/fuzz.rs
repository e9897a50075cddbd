//! Bounded fuzzing of every reader (`unshuffle::bench::fuzz`): thousands of mutations of a
//! valid file each, every one of which must end in `Ok` or a clear error, never a panic.
//! Seeded like every test (`UNSHUFFLE_TEST_SEED` replays a run); `FUZZ_CASES` sets the
//! mutations per reader (default 10 000). `unshuffle bench fuzz` is the long run.

use crate::common::*;
use std::path::PathBuf;
use unshuffle::bench::fuzz::{self, TARGETS};

fn fuzz_all(names: &[&str]) {
    let cases = std::env::var("FUZZ_CASES")
        .ok()
        .and_then(|v| v.parse().ok())
        .unwrap_or(10_000);
    let data = PathBuf::from(env!("CARGO_MANIFEST_DIR")).join("data");
    for name in names {
        let target = TARGETS.iter().find(|t| t.name == *name).unwrap();
        let (_, seed) = rng(&format!("fuzz {name}"));
        let o = fuzz::run(target, &data, 0..cases, seed, &mut || {}).unwrap();
        assert_eq!(
            o.panics, 0,
            "{name}: {} of {cases} mutations panicked (seed {seed}); the first: {:?}",
            o.panics, o.first_panic
        );
        eprintln!(
            "{name}: {cases} mutations, {} still read, the rest refused",
            o.read
        );
    }
}

#[test]
fn npy_files() {
    fuzz_all(&["npy f32", "npy u32"]);
}

#[test]
fn weights_files() {
    fuzz_all(&["safetensors"]);
}

#[test]
fn episode_files() {
    fuzz_all(&["episode.json"]);
}

#[test]
fn token_sets() {
    fuzz_all(&[
        "tokens meta.json",
        "tokens query.npy",
        "tokens query_mask.npy",
        "tokens points.npy",
    ]);
}

#[test]
fn frame_files() {
    fuzz_all(&["frames poses.npy", "frames depth.npy"]);
}

#[test]
fn recording_files() {
    fuzz_all(&["intrinsics.json", "openables.json"]);
}

/// Every reader is fuzzed by one of the tests above.
#[test]
fn every_target_is_in_a_test() {
    let source = include_str!("fuzz.rs");
    for t in TARGETS {
        assert!(source.contains(&format!("\"{}\"", t.name)), "{}", t.name);
    }
}
