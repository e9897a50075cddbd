//! The command line end to end on the native backend: init, eps, sample, schedule, eval (table,
//! paired differences, dumps), and errors that name the bad file.

use crate::common::*;
use crate::model_reference::random_batch;
use std::path::Path;
use unshuffle::io::npy;

#[test]
fn init_eps_and_sample_write_their_files() {
    let dir = std::env::temp_dir().join(format!("unshuffle-cli-{}", std::process::id()));
    let (mut rng, _) = rng("cli batch");
    let batch = random_batch(&mut rng, 3, 4, 5);
    batch.write(&dir.join("batch")).unwrap();
    let p = |name: &str| dir.join(name).to_string_lossy().to_string();
    ok(&[
        "init",
        "--config",
        "small",
        "--seed",
        "3",
        "--out",
        &p("w.safetensors"),
    ]);
    ok(&[
        "eps",
        "--weights",
        &p("w.safetensors"),
        "--batch",
        &p("batch"),
        "--t",
        "500",
        "--out",
        &p("eps.npy"),
    ]);
    let eps = npy::read_f32(&dir.join("eps.npy"), 3).unwrap();
    assert_eq!(eps.shape, [3, 4, 10]);
    ok(&[
        "sample",
        "--weights",
        &p("w.safetensors"),
        "--batch",
        &p("batch"),
        "--sample-steps",
        "5",
        "--chains",
        "2",
        "--seed",
        "9",
        "--out",
        &p("out"),
    ]);
    let read = |name: &str, rank| {
        npy::read_f32(&Path::new(&p("out")).join(name), rank)
            .unwrap()
            .shape
    };
    assert_eq!(read("x0.npy", 4), [3, 2, 4, 10]);
    assert_eq!(read("x0_mean.npy", 3), [3, 4, 10]);
    assert_eq!(read("spread.npy", 2), [3, 4]);
    // The same seed gives the same chains.
    let first = npy::read_f32(&dir.join("out/x0.npy"), 4).unwrap();
    ok(&[
        "sample",
        "--weights",
        &p("w.safetensors"),
        "--batch",
        &p("batch"),
        "--sample-steps",
        "5",
        "--chains",
        "2",
        "--seed",
        "9",
        "--out",
        &p("out"),
    ]);
    assert_eq!(npy::read_f32(&dir.join("out/x0.npy"), 4).unwrap(), first);

    // The pointer decoder also writes the chain-averaged assignment probabilities.
    ok(&[
        "init",
        "--config",
        "small",
        "--decoder",
        "pointer",
        "--out",
        &p("wp.safetensors"),
    ]);
    ok(&[
        "sample",
        "--weights",
        &p("wp.safetensors"),
        "--batch",
        &p("batch"),
        "--sample-steps",
        "4",
        "--chains",
        "2",
        "--out",
        &p("outp"),
    ]);
    let assign = npy::read_f32(&dir.join("outp/assign.npy"), 3).unwrap();
    assert_eq!(assign.shape, [3, 4, 6]);
    for (row, p) in assign.data.chunks(6).enumerate() {
        let total: f32 = p.iter().sum();
        let real = batch.query_mask[row] != 0;
        assert!(
            if real {
                (total - 1.0).abs() < 1e-5
            } else {
                total == 0.0
            },
            "row {row}: {total}"
        );
    }

    // A broken input names its file and fails without a panic.
    std::fs::write(dir.join("batch/context_mask.npy"), b"not numpy").unwrap();
    let out = unshuffle(&[
        "eps",
        "--weights",
        &p("w.safetensors"),
        "--batch",
        &p("batch"),
        "--t",
        "1",
        "--out",
        &p("e.npy"),
    ]);
    let err = String::from_utf8_lossy(&out.stderr);
    assert!(
        !out.status.success() && err.contains("context_mask.npy") && !err.contains("panicked"),
        "{err}"
    );
    let out = unshuffle(&[
        "sample",
        "--weights",
        &p("w.safetensors"),
        "--batch",
        &p("batch"),
        "--sample-steps",
        "2",
        "--out",
        &p("o"),
    ]);
    assert!(!out.status.success());
    std::fs::remove_dir_all(&dir).unwrap();
}

#[test]
fn schedule_prints_the_step_list_as_json() {
    let out = ok(&[
        "schedule",
        "--timesteps",
        "1000",
        "--sample-steps",
        "10",
        "--json",
    ]);
    let v: serde_json::Value = serde_json::from_str(&out).unwrap();
    assert_eq!(v["m"].as_array().unwrap().len(), 1000);
    assert_eq!(
        v["steps"],
        serde_json::json!([999, 874, 749, 624, 499, 374, 249, 124, 1, 0])
    );
    assert_eq!(v["var"][0].as_f64().unwrap() as f32, 0.001998);
    let out = unshuffle(&["schedule", "--sample-steps", "2"]);
    assert!(!out.status.success());
    assert!(String::from_utf8_lossy(&out.stderr).contains("3..=1000"));
}

#[test]
fn gen_perceive_and_fit_gmm_write_their_files() {
    let dir = std::env::temp_dir().join(format!("unshuffle-cli-perceive-{}", std::process::id()));
    let p = |name: &str| dir.join(name).to_string_lossy().to_string();
    ok(&[
        "gen",
        "--split",
        "val",
        "--episodes",
        "2",
        "--out",
        &p("episodes"),
    ]);
    let summary = ok(&[
        "perceive",
        "--episodes",
        &p("episodes"),
        "--out",
        &p("tokens"),
        "--json",
    ]);
    let q: serde_json::Value = serde_json::from_str(&summary).unwrap();
    assert_eq!(q["episodes"], 2);
    let data = unshuffle::tokens::TokenDataset::read(&dir.join("tokens")).unwrap();
    assert_eq!(data.batch.episodes, 2);
    assert!(data
        .batch
        .query
        .iter()
        .chain(&data.target)
        .all(|v| v.is_finite()));

    // fit-gmm: two scenes, the second with two components.
    let pts: Vec<f32> = (0..60)
        .flat_map(|i| {
            let c = if i < 40 { 0.0 } else { 3.0 };
            [
                c + (i % 7) as f32 * 0.01,
                (i % 5) as f32 * 0.02,
                (i % 3) as f32 * 0.03,
            ]
        })
        .collect();
    let scene: Vec<u32> = (0..60).map(|i| (i >= 20) as u32).collect();
    let labels: Vec<u32> = (0..60).map(|i| (i >= 40) as u32).collect();
    let input = dir.join("gmm_in");
    npy::write(&input.join("points.npy"), &[60, 3], &pts).unwrap();
    npy::write(&input.join("scene.npy"), &[60], &scene).unwrap();
    npy::write(&input.join("labels.npy"), &[60], &labels).unwrap();
    ok(&[
        "fit-gmm",
        "--input",
        &p("gmm_in"),
        "--out",
        &p("gmm_out"),
        "--max-iter",
        "50",
    ]);
    let w = npy::read_f32(&dir.join("gmm_out/weights.npy"), 2).unwrap();
    assert_eq!(w.shape, [2, 2]);
    assert!((w.data[0] - 1.0).abs() < 1e-6 && w.data[1] == 0.0);
    assert!((w.data[2] - 0.5).abs() < 1e-6 && (w.data[3] - 0.5).abs() < 1e-6);
    let empty = npy::read::<u8>(&dir.join("gmm_out/empty.npy"), 2).unwrap();
    assert_eq!(empty.data, vec![0, 1, 0, 0]);
    assert_eq!(
        npy::read_f32(&dir.join("gmm_out/covariances.npy"), 4)
            .unwrap()
            .shape,
        [2, 2, 3, 3]
    );
    assert_eq!(
        npy::read::<u32>(&dir.join("gmm_out/iterations.npy"), 1)
            .unwrap()
            .shape,
        [2]
    );

    // Unsorted scenes are refused, naming the file.
    let mut bad = scene.clone();
    bad.swap(0, 59);
    npy::write(&input.join("scene.npy"), &[60], &bad).unwrap();
    let out = unshuffle(&["fit-gmm", "--input", &p("gmm_in"), "--out", &p("gmm_out")]);
    let err = String::from_utf8_lossy(&out.stderr);
    assert!(
        !out.status.success() && err.contains("scene.npy") && err.contains("not sorted"),
        "{err}"
    );
    std::fs::remove_dir_all(&dir).unwrap();
}

#[test]
fn eval_prints_the_table_and_dumps_every_episode() {
    // Two shipped episodes from their shipped tokens, few chains and steps: the table, the
    // paired differences, and one dump per episode and method with SPEC's fields.
    let data = Path::new(env!("CARGO_MANIFEST_DIR")).join("data");
    let dump = std::env::temp_dir().join(format!("unshuffle-cli-eval-{}", std::process::id()));
    let d = |name: &str| data.join(name).to_string_lossy().to_string();
    let out = ok(&[
        "eval",
        "--episodes",
        &d("episodes"),
        "--tokens",
        &d("tokens"),
        "--limit",
        "2",
        "--weights",
        &d("pointer.safetensors"),
        "--method",
        "diffusion",
        "--method",
        "direct",
        "--chains",
        "2",
        "--sample-steps",
        "5",
        "--dump",
        &dump.to_string_lossy(),
    ]);
    assert!(
        out.contains("diffusion pointer") && out.contains("direct"),
        "{out}"
    );
    assert!(
        out.contains("paired differences, diffusion pointer minus each row"),
        "{out}"
    );
    for method in ["diffusion_pointer", "direct"] {
        for id in ["test_000_00", "test_001_00"] {
            let path = dump.join(method).join(format!("{id}.json"));
            let text = std::fs::read_to_string(&path).unwrap_or_else(|e| panic!("{path:?}: {e}"));
            let v: serde_json::Value = serde_json::from_str(&text).unwrap();
            assert_eq!(v["id"], id);
            for key in ["success", "fixed_strict"] {
                assert!(v["metrics"][key].is_number(), "{path:?}: metrics.{key}");
            }
            assert!(v["moves"].is_array());
            let objects = v["objects"].as_array().unwrap();
            assert!(!objects.is_empty());
            for o in objects {
                assert!(o["name"].is_string() && o["pickupable"].is_boolean());
                for pose in ["goal", "start", "end"] {
                    assert_eq!(o[pose]["corners"].as_array().unwrap().len(), 8, "{pose}");
                    assert_eq!(o[pose]["center"].as_array().unwrap().len(), 3, "{pose}");
                }
            }
        }
    }
    std::fs::remove_dir_all(&dump).unwrap();
}

/// `eval --weights` without `--rule` perceives with the rule the model's training tokens were
/// made with (the shipped model's: v2, though v3 is the default), and with `--rule v3` it is
/// refused, naming the difference, unless `--allow-settings-mismatch` is given.
#[test]
fn eval_with_a_model_perceives_with_its_rule_unless_told() {
    let data = Path::new(env!("CARGO_MANIFEST_DIR")).join("data");
    let d = |name: &str| data.join(name).to_string_lossy().to_string();
    let (episodes, weights) = (d("episodes"), d("pointer.safetensors"));
    let eval = |rule: &[&str]| {
        let mut a = vec![
            "eval",
            "--episodes",
            &episodes,
            "--limit",
            "1",
            "--weights",
            &weights,
            "--method",
            "direct",
        ];
        a.extend_from_slice(rule);
        unshuffle(&a)
    };
    let followed = eval(&[]);
    assert!(
        followed.status.success(),
        "{}",
        String::from_utf8_lossy(&followed.stderr)
    );
    let told = eval(&["--rule", "v3"]);
    let err = String::from_utf8_lossy(&told.stderr);
    assert!(
        !told.status.success()
            && err.contains("diff.rule: \"v2\" vs \"v3\"")
            && err.contains("--allow-settings-mismatch"),
        "{err}"
    );
    let allowed = eval(&["--rule", "v3", "--allow-settings-mismatch"]);
    let err = String::from_utf8_lossy(&allowed.stderr);
    assert!(allowed.status.success() && err.contains("warning"), "{err}");
}

/// A run split in shards (`--skip/--limit`, a dump each) and merged gives the whole run's
/// metrics and failure breakdown, diffusion and the stored partners included (its noise is keyed by the episode's index in the whole set);
/// overlapping shards are refused.
#[test]
fn sharded_runs_merge_into_the_whole_runs_table() {
    let data = Path::new(env!("CARGO_MANIFEST_DIR")).join("data");
    let root = std::env::temp_dir().join(format!("unshuffle-cli-merge-{}", std::process::id()));
    let d = |name: &str| data.join(name).to_string_lossy().to_string();
    let dump = |name: &str| root.join(name).to_string_lossy().to_string();
    let eval = |extra: &[&str]| {
        let mut args = vec![
            "eval".to_string(),
            "--episodes".into(),
            d("episodes"),
            "--tokens".into(),
            d("tokens"),
            "--weights".into(),
            d("pointer.safetensors"),
            "--chains".into(),
            "2".into(),
            "--sample-steps".into(),
            "5".into(),
            "--json".into(),
        ];
        for m in ["diffusion", "direct", "km-geometry", "partners"] {
            args.extend(["--method".to_string(), m.to_string()]);
        }
        args.extend(extra.iter().map(|s| s.to_string()));
        let args: Vec<&str> = args.iter().map(String::as_str).collect();
        serde_json::from_str::<serde_json::Value>(&ok(&args)).unwrap()
    };
    let whole = eval(&["--limit", "5"]);
    eval(&["--limit", "3", "--dump", &dump("a")]);
    eval(&["--skip", "3", "--limit", "2", "--dump", &dump("b")]);
    let merged: serde_json::Value =
        serde_json::from_str(&ok(&["merge", &dump("b"), &dump("a"), "--json"])).unwrap();
    let (whole, merged) = (whole.as_array().unwrap(), merged.as_array().unwrap());
    assert_eq!(whole.len(), merged.len());
    for (w, m) in whole.iter().zip(merged) {
        assert_eq!(w["method"], m["method"]);
        assert_eq!(w["summary"], m["summary"], "{}", w["method"]);
        assert_eq!(m["episodes"], 5);
        // The failure breakdown travels through the dumps with the metrics.
        let failed = &m["summary"]["failures"]["failed_episodes"];
        assert!(failed.is_number(), "{}: {}", w["method"], m["summary"]);
    }
    let out = unshuffle(&["merge", &dump("a"), &dump("a")]);
    assert!(!out.status.success());
    assert!(String::from_utf8_lossy(&out.stderr).contains("shards must not overlap"));
    std::fs::remove_dir_all(&root).unwrap();
}

/// `bench chains --against-pytorch` with a stand-in for the PyTorch script (a shell script that
/// prints a JSON line, as `pytorch_chains.py --json` does): every round runs it, the ratio is
/// the median of the rounds' with their range, and a script that fails is named.
#[test]
fn bench_chains_compares_in_rounds_against_the_pytorch_script() {
    let dir = std::env::temp_dir().join(format!("unshuffle-against-{}", std::process::id()));
    std::fs::create_dir_all(&dir).unwrap();
    let log = dir.join("calls");
    let script = dir.join("fake.sh");
    std::fs::write(
        &script,
        format!(
            "echo \"$@\" >> {}\necho '{{\"chain_steps_per_s\": 1e9, \"threads\": 2, \"torch\": \"fake\", \"device\": \"cpu\"}}'\n",
            log.display()
        ),
    )
    .unwrap();
    let run = |script: &Path| {
        let script = script.to_string_lossy().to_string();
        unshuffle(&[
            "bench",
            "chains",
            "--backend",
            "cpu",
            "--config",
            "small",
            "--chains",
            "64",
            "--min-seconds",
            "0.05",
            "--rounds",
            "3",
            "--against-pytorch",
            "/bin/sh",
            "--pytorch-script",
            &script,
        ])
    };
    let out = run(&script);
    assert!(
        out.status.success(),
        "{}",
        String::from_utf8_lossy(&out.stderr)
    );
    let table = String::from_utf8(out.stdout).unwrap();
    let calls = std::fs::read_to_string(&log).unwrap();
    assert_eq!(calls.lines().count(), 3, "one script run a round: {calls}");
    assert!(
        calls
            .lines()
            .all(|l| l.contains("--config small --chains 64 --device cpu")),
        "{calls}"
    );
    // Against 1e9 chain-steps/s every ratio rounds to 0.00.
    assert!(table.contains("0.00x (0.00-0.00x, 3 rounds)"), "{table}");
    assert!(table.contains("PyTorch fake on cpu, 2 threads"), "{table}");
    let broken = dir.join("broken.sh");
    std::fs::write(&broken, "echo 'no torch here' >&2\nexit 3\n").unwrap();
    let out = run(&broken);
    let err = String::from_utf8_lossy(&out.stderr);
    assert!(
        !out.status.success() && err.contains("broken.sh") && err.contains("no torch here"),
        "{err}"
    );
    std::fs::remove_dir_all(&dir).unwrap();
}

/// v3's median settings out of range are refused by name before any episode is perceived.
#[test]
fn perceive_refuses_a_median_its_kernel_cannot_take() {
    let out = std::env::temp_dir().join(format!("unshuffle-cli-median-{}", std::process::id()));
    let out = out.to_string_lossy().to_string();
    for (flag, value, says) in [
        ("--median", "4", "median 4: at most 3"),
        ("--median-noise", "1.5", "median noise 1.5"),
        ("--median-from", "2", "median from 2"),
    ] {
        let run = unshuffle(&[
            "perceive",
            "--episodes",
            "data/episodes",
            "--out",
            &out,
            flag,
            value,
        ]);
        let err = String::from_utf8_lossy(&run.stderr);
        assert!(
            !run.status.success() && err.contains(says) && !err.contains("panicked"),
            "{flag} {value}: {err}"
        );
        assert!(
            !std::path::Path::new(&out).exists(),
            "{flag} {value}: output written"
        );
    }
}
