//! Sharded runs (`--shard I/N`, `unshuffle merge`): perceive's shards merge into the whole
//! run's token set byte for byte, and eval's shards give the whole run's episodes.

use crate::common::*;
use std::path::{Path, PathBuf};

fn episodes() -> String {
    PathBuf::from(env!("CARGO_MANIFEST_DIR"))
        .join("data/episodes")
        .to_string_lossy()
        .to_string()
}

fn temp(name: &str) -> PathBuf {
    let dir = std::env::temp_dir().join(format!("unshuffle-shard-{name}-{}", std::process::id()));
    let _ = std::fs::remove_dir_all(&dir);
    std::fs::create_dir_all(&dir).unwrap();
    dir
}

fn s(p: &Path) -> String {
    p.to_string_lossy().to_string()
}

#[test]
fn sharded_perceive_merges_into_the_whole_run_byte_for_byte() {
    let dir = temp("perceive");
    let eps = episodes();
    let perceive = |extra: &[&str], out: &Path| {
        let (out, mut args) = (s(out), vec!["perceive", "--episodes", &eps, "--limit", "5"]);
        args.extend(extra);
        args.extend(["--out", &out]);
        ok(&args);
    };
    let whole = dir.join("whole");
    perceive(&[], &whole);
    let shards: Vec<PathBuf> = (0..3).map(|i| dir.join(format!("shard{i}"))).collect();
    for (i, out) in shards.iter().enumerate() {
        perceive(&["--shard", &format!("{i}/3")], out);
    }
    // Given in any order.
    let merged = dir.join("merged");
    ok(&[
        "merge",
        &s(&shards[2]),
        &s(&shards[0]),
        &s(&shards[1]),
        "--out",
        &s(&merged),
    ]);
    let mut files: Vec<_> = std::fs::read_dir(&whole)
        .unwrap()
        .map(|f| f.unwrap().file_name())
        .collect();
    files.sort();
    assert!(files.len() >= 7, "{files:?}");
    for f in &files {
        let (a, b) = (
            std::fs::read(whole.join(f)).unwrap(),
            std::fs::read(merged.join(f)),
        );
        assert_eq!(Some(a), b.ok(), "{f:?} differs");
    }
    // A shard given twice is refused, naming it.
    let out = unshuffle(&[
        "merge",
        &s(&shards[0]),
        &s(&shards[0]),
        "--out",
        &s(&dir.join("twice")),
    ]);
    let err = String::from_utf8_lossy(&out.stderr);
    assert!(
        !out.status.success() && err.contains("must not overlap"),
        "{err}"
    );
    std::fs::remove_dir_all(&dir).unwrap();
}

#[test]
fn sharded_eval_gives_the_whole_runs_episodes() {
    let dir = temp("eval");
    let eps = episodes();
    let weights = s(&PathBuf::from(env!("CARGO_MANIFEST_DIR")).join("data/pointer.safetensors"));
    // Three episodes: shard 0/2 is [0, 1), shard 1/2 is [1, 3).
    let three = dir.join("three");
    std::fs::create_dir_all(&three).unwrap();
    for e in &unshuffle::sim::episode::Episode::list(Path::new(&eps)).unwrap()[..3] {
        let to = three.join(e.file_name().unwrap());
        std::fs::create_dir_all(&to).unwrap();
        std::fs::copy(e.join("episode.json"), to.join("episode.json")).unwrap();
    }
    let three = s(&three);
    let run = |extra: &[&str], dump: &Path| {
        let d = s(dump);
        let mut args = vec![
            "eval",
            "--episodes",
            &three,
            "--weights",
            &weights,
            "--method",
            "diffusion",
            "--method",
            "km-geometry",
            "--sample-steps",
            "10",
            "--chains",
            "4",
            "--dump",
            &d,
        ];
        args.extend(extra);
        ok(&args);
    };
    let (whole, a, b) = (dir.join("whole"), dir.join("a"), dir.join("b"));
    run(&[], &whole);
    run(&["--shard", "0/2"], &a);
    run(&["--shard", "1/2"], &b);
    let read = |p: PathBuf| -> serde_json::Value {
        serde_json::from_str(&std::fs::read_to_string(p).unwrap()).unwrap()
    };
    for method in ["diffusion_pointer", "km_geometry_colour"] {
        let mut n = 0;
        for f in std::fs::read_dir(whole.join(method)).unwrap() {
            let name = f.unwrap().file_name();
            let w = read(whole.join(method).join(&name));
            let part = [&a, &b]
                .iter()
                .map(|d| d.join(method).join(&name))
                .find(|p| p.exists())
                .unwrap_or_else(|| panic!("{name:?} in no shard"));
            let p = read(part);
            assert_eq!(w["moves"], p["moves"], "{method} {name:?}");
            assert_eq!(w["metrics"], p["metrics"], "{method} {name:?}");
            n += 1;
        }
        assert_eq!(n, 3, "{method}");
    }
    std::fs::remove_dir_all(&dir).unwrap();
}
