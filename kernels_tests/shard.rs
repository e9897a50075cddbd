//! Sharded runs (`--shard I/N`, `unshuffle merge`): perceive's shards merge into the whole
//! run's token set byte for byte, and eval's shards give the whole run's episodes; a missing,
//! repeated or foreign shard is refused by name.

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
    // A shard given twice, a shard missing, a shard of another selection and a whole run
    // beside shards are refused, each named.
    let foreign = dir.join("foreign");
    perceive(&["--shard", "3/4"], &foreign);
    let refused = |inputs: &[&PathBuf], want: &[&str]| {
        let out_dir = s(&dir.join("refused"));
        let mut args: Vec<String> = vec!["merge".into()];
        args.extend(inputs.iter().map(|p| s(p)));
        args.extend(["--out".into(), out_dir]);
        let args: Vec<&str> = args.iter().map(String::as_str).collect();
        let out = unshuffle(&args);
        let err = String::from_utf8_lossy(&out.stderr);
        assert!(!out.status.success(), "{args:?} merged");
        for w in want {
            assert!(err.contains(w), "{args:?}: {err}");
        }
        assert!(!dir.join("refused").exists(), "{args:?} wrote");
    };
    refused(
        &[&shards[0], &shards[1], &shards[0]],
        &["shard 0/3 is also", "give each shard once"],
    );
    refused(
        &[&shards[2], &shards[0]],
        &["shard 1/3 (episodes 1 to 2 of the set)", "missing"],
    );
    refused(
        &[&shards[0], &shards[1], &foreign],
        &["foreign", "shards of another run do not merge"],
    );
    refused(&[&shards[0], &whole], &["records no shard"]);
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
    // One shard alone is refused, naming the missing one.
    let out = unshuffle(&["merge", &s(&a)]);
    let err = String::from_utf8_lossy(&out.stderr);
    assert!(
        !out.status.success() && err.contains("shard 1/2 (episodes 1 to 2 of the set)"),
        "{err}"
    );
    ok(&["merge", &s(&b), &s(&a)]);
    std::fs::remove_dir_all(&dir).unwrap();
}
