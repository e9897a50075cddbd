//! `unshuffle train` killed (SIGKILL) at random moments and resumed each time: every file left
//! under its final name reads, and the run ends bit for bit where an uninterrupted one does.
//! `KILL_CASES` sets the kills (default 20).

use crate::common::*;
use rand::Rng;
use std::path::Path;
use std::process::Command;
use std::time::{Duration, Instant};
use unshuffle::model::Weights;
use unshuffle::train::fixture::synthetic_dataset;

const STEPS: usize = 40;

fn train(data: &Path, out: &Path, resume: bool) -> Command {
    let mut c = Command::new(env!("CARGO_BIN_EXE_unshuffle"));
    let p = |p: &Path| p.to_string_lossy().to_string();
    c.args([
        "--backend",
        "cpu",
        "train",
        "--config",
        "small",
        "--decoder",
        "pointer",
    ])
    .args(["--steps", &STEPS.to_string(), "--batch", "4", "--seed", "5"])
    .args(["--checkpoint-every", "1", "--val-every", "3"])
    .args([
        "--data",
        &p(&data.join("train")),
        "--val",
        &p(&data.join("val")),
    ])
    .args(["--out", &p(out)])
    .stdout(std::process::Stdio::null())
    .stderr(std::process::Stdio::null());
    if resume {
        c.arg("--resume");
    }
    c
}

#[test]
fn train_killed_at_random_moments_resumes_bit_for_bit() {
    let kills: usize = std::env::var("KILL_CASES")
        .ok()
        .and_then(|v| v.parse().ok())
        .unwrap_or(20);
    let (mut rng, _) = rng("kill train");
    let dir = std::env::temp_dir().join(format!("unshuffle-kill-{}", std::process::id()));
    let _ = std::fs::remove_dir_all(&dir);
    synthetic_dataset(1, 32, 4)
        .write(&dir.join("train"))
        .unwrap();
    synthetic_dataset(2, 8, 4).write(&dir.join("val")).unwrap();
    let straight = dir.join("straight/w.safetensors");
    let t0 = Instant::now();
    assert!(train(&dir, &straight, false).status().unwrap().success());
    let whole = t0.elapsed();
    let killed = dir.join("killed/w.safetensors");
    let checkpoint = killed.with_extension("opt.safetensors");
    let mut interrupted = 0;
    for _ in 0..kills {
        // A moment within what is left of the run (its log has a line a step so far).
        let logged = std::fs::read_to_string(killed.with_extension("loss.jsonl"))
            .map_or(0, |l| l.lines().count());
        let left = (STEPS - logged.min(STEPS)) as f64 / STEPS as f64;
        let mut child = train(&dir, &killed, checkpoint.exists()).spawn().unwrap();
        let at = whole.mul_f64(rng.random_range(0.0..1.0) * left + 0.02);
        std::thread::sleep(at.min(Duration::from_secs(30)));
        interrupted += child.try_wait().unwrap().is_none() as usize;
        let _ = child.kill();
        child.wait().unwrap();
        // Whatever is under a final name is whole.
        if killed.exists() {
            Weights::load(&killed).unwrap();
        }
    }
    // Finish the run (from its checkpoint, or from the start if no checkpoint was reached).
    let status = train(&dir, &killed, checkpoint.exists()).status().unwrap();
    assert!(status.success());
    eprintln!("{kills} kills ({interrupted} mid-run) of a {whole:?} run");
    assert!(interrupted > 0, "no kill landed while the run was going");
    assert_eq!(
        std::fs::read(&straight).unwrap(),
        std::fs::read(&killed).unwrap(),
        "the resumed run's weights differ from the uninterrupted run's"
    );
    let log = |w: &Path| std::fs::read_to_string(w.with_extension("loss.jsonl")).unwrap();
    assert_eq!(log(&straight), log(&killed));
    std::fs::remove_dir_all(&dir).unwrap();
}

/// Two `gen` runs into one directory: the second fails at once, naming the first, which
/// completes; while it runs nothing is under the final name (the set appears whole at the
/// end), and every episode directory it wrote reads back.
#[test]
fn a_second_run_into_a_directory_being_written_fails_at_once() {
    let dir = std::env::temp_dir().join(format!("unshuffle-two-{}", std::process::id()));
    let _ = std::fs::remove_dir_all(&dir);
    let gen = || {
        let mut c = Command::new(env!("CARGO_BIN_EXE_unshuffle"));
        c.args([
            "gen",
            "--split",
            "val",
            "--episodes",
            "6",
            "--frames",
            "--out",
        ])
        .arg(&dir)
        .stdout(std::process::Stdio::null())
        .stderr(std::process::Stdio::piped());
        c
    };
    let first = gen().spawn().unwrap();
    // The lock file beside the set holds its run's pid once the lock is taken.
    let lock = dir.with_file_name(format!(
        ".{}.lock",
        dir.file_name().unwrap().to_string_lossy()
    ));
    let held = || std::fs::read_to_string(&lock).is_ok_and(|t| !t.trim().is_empty());
    let t0 = Instant::now();
    while !held() && t0.elapsed() < Duration::from_secs(30) {
        std::thread::sleep(Duration::from_millis(5));
    }
    // At any moment the set is under its name whole (6 episodes) or not at all.
    let whole_or_absent = || {
        !dir.exists() || unshuffle::sim::episode::Episode::list(&dir).is_ok_and(|e| e.len() == 6)
    };
    let mut half_written = !whole_or_absent();
    let t1 = Instant::now();
    let second = gen().output().unwrap();
    let refused_in = t1.elapsed();
    half_written |= !whole_or_absent();
    let first = first.wait_with_output().unwrap();
    assert!(
        first.status.success(),
        "{}",
        String::from_utf8_lossy(&first.stderr)
    );
    assert!(!second.status.success());
    let err = String::from_utf8_lossy(&second.stderr);
    assert!(err.contains("another unshuffle run"), "{err}");
    assert!(
        refused_in < Duration::from_secs(2),
        "refused after {refused_in:?}"
    );
    assert!(!half_written, "the set was visible before it was whole");
    let episodes = unshuffle::sim::episode::Episode::list(&dir).unwrap();
    assert_eq!(episodes.len(), 6);
    for e in &episodes {
        unshuffle::sim::episode::Episode::read(e).unwrap();
    }
    // Released with its run: a third run may take it.
    drop(unshuffle::io::OutputLock::beside(&dir).unwrap());
    std::fs::remove_dir_all(&dir).unwrap();
}
