//! Training sets of conditions: `perceive --condition` observes the episodes as `eval
//! --condition` does and records the condition in the token set; one `train` takes several
//! sets of one perception's tokens and its weights name each set and condition.

use crate::common::*;
use std::path::{Path, PathBuf};

fn s(p: &Path) -> String {
    p.to_string_lossy().to_string()
}

fn meta(set: &Path) -> serde_json::Value {
    serde_json::from_str(&std::fs::read_to_string(set.join("meta.json")).unwrap()).unwrap()
}

#[test]
fn two_conditions_perceived_apart_train_one_model_that_names_both() {
    let dir = std::env::temp_dir().join(format!("unshuffle-conditions-{}", std::process::id()));
    let _ = std::fs::remove_dir_all(&dir);
    std::fs::create_dir_all(&dir).unwrap();
    let eps = s(&PathBuf::from(env!("CARGO_MANIFEST_DIR")).join("data/episodes"));
    let perceive = |extra: &[&str], out: &Path| {
        let out = s(out);
        let mut args = vec![
            "perceive",
            "--episodes",
            &eps,
            "--limit",
            "2",
            "--out",
            &out,
        ];
        args.extend(extra);
        ok(&args);
    };
    let (clean, noisy, v2) = (dir.join("clean"), dir.join("noisy"), dir.join("v2"));
    perceive(&[], &clean);
    perceive(&["--condition", "frames=32+depth=0.02"], &noisy);
    // The condition is recorded as eval writes it, its depth noise in the settings; a clean
    // set records none (as before conditions were recorded).
    let (mc, mn) = (meta(&clean), meta(&noisy));
    assert!(mc.get("condition").is_none(), "{mc}");
    assert_eq!(mn["condition"], "frames=32+depth=0.02");
    assert_eq!(mn["perception"]["depth_noise"], 0.02);
    assert_eq!(mc["perception"]["depth_noise"], 0.0);
    // The exploration budget changed the observations: other tokens than clean's.
    assert_ne!(
        std::fs::read(clean.join("query.npy")).unwrap(),
        std::fs::read(noisy.join("query.npy")).unwrap()
    );
    // Merging is for shards of one run: two conditions are refused, named.
    let out = unshuffle(&["merge", &s(&clean), &s(&noisy), "--out", &s(&dir.join("m"))]);
    let err = String::from_utf8_lossy(&out.stderr);
    assert!(
        !out.status.success() && err.contains("condition frames=32+depth=0.02"),
        "{err}"
    );
    // One train call on both.
    let w = dir.join("w.safetensors");
    let train = |data: &[&Path], out: &Path| {
        let mut args = vec!["train".to_string()];
        for d in data {
            args.extend(["--data".into(), s(d)]);
        }
        args.extend(
            [
                "--val",
                &s(&clean),
                "--steps",
                "2",
                "--batch",
                "2",
                "--checkpoint-every",
                "2",
                "--val-every",
                "2",
                "--out",
                &s(out),
            ]
            .map(String::from),
        );
        unshuffle(&args.iter().map(String::as_str).collect::<Vec<_>>())
    };
    let out = train(&[&clean, &noisy], &w);
    assert!(
        out.status.success(),
        "{}",
        String::from_utf8_lossy(&out.stderr)
    );
    let config = unshuffle::model::Weights::load(&w).unwrap().config;
    let sets: Vec<(String, usize, String)> = config
        .training_sets
        .iter()
        .map(|t| (t.path.clone(), t.episodes, t.condition.clone()))
        .collect();
    assert_eq!(
        sets,
        [
            (s(&clean), 2, "clean".to_string()),
            (s(&noisy), 2, "frames=32+depth=0.02".to_string())
        ]
    );
    assert_eq!(
        config.training_sets[1].perception.as_ref().unwrap()["depth_noise"],
        0.02
    );
    // Sets of another perception's tokens are refused, naming what differs.
    perceive(&["--rule", "v2"], &v2);
    let out = train(&[&clean, &v2], &dir.join("w2.safetensors"));
    let err = String::from_utf8_lossy(&out.stderr);
    assert!(
        !out.status.success() && err.contains("v2") && err.contains("diff.rule"),
        "{err}"
    );
    std::fs::remove_dir_all(&dir).unwrap();
}
