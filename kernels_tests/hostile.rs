//! The hostile cases of docs/reliability.md, run through the command line as a user would:
//! each must end in exit 1 with a message that names the file or argument and the value,
//! never a panic (101), an abort (134) or a NaN result with exit 0.

use std::path::{Path, PathBuf};
use std::process::Command;
use unshuffle::io::npy;
use unshuffle::scene::camera::Intrinsics;
use unshuffle::scene::frames::Stage;
use unshuffle::sim::episode::Episode;
use unshuffle::sim::frames::render_stage;

pub(crate) fn shipped() -> PathBuf {
    PathBuf::from(env!("CARGO_MANIFEST_DIR")).join("data")
}

pub(crate) fn first_episode() -> PathBuf {
    Episode::list(&shipped().join("episodes"))
        .unwrap()
        .remove(0)
}

/// Runs the CLI on the native backend; (exit code, stdout, stderr).
pub(crate) fn unshuffle(args: &[String]) -> (Option<i32>, String, String) {
    let out = Command::new(env!("CARGO_BIN_EXE_unshuffle"))
        .args(["--backend", "cpu"])
        .args(args)
        .output()
        .expect("run unshuffle");
    let text = |b: Vec<u8>| String::from_utf8_lossy(&b).to_string();
    (out.status.code(), text(out.stdout), text(out.stderr))
}

/// The command fails cleanly (exit 1) and its message holds every one of `expect`.
pub(crate) fn refused(name: &str, args: &[String], expect: &[&str]) {
    let (code, _, err) = unshuffle(args);
    assert_eq!(code, Some(1), "{name}: exit {code:?} for {args:?}: {err}");
    assert!(!err.contains("panicked"), "{name}: {err}");
    for e in expect {
        assert!(err.contains(e), "{name}: `{e}` not in: {err}");
    }
}

pub(crate) struct Scratch(pub(crate) PathBuf);

impl Scratch {
    pub(crate) fn new(test: &str) -> Self {
        let dir =
            std::env::temp_dir().join(format!("unshuffle-hostile-{test}-{}", std::process::id()));
        let _ = std::fs::remove_dir_all(&dir);
        std::fs::create_dir_all(&dir).unwrap();
        Self(dir)
    }

    pub(crate) fn path(&self, name: &str) -> String {
        self.0.join(name).to_string_lossy().to_string()
    }

    /// A copy of the first shipped episode (in `name/e`), its JSON edited by `edit`.
    pub(crate) fn episode(&self, name: &str, edit: impl FnOnce(&mut serde_json::Value)) -> String {
        let dir = self.0.join(name).join("e");
        std::fs::create_dir_all(&dir).unwrap();
        let text = std::fs::read_to_string(first_episode().join("episode.json")).unwrap();
        let mut v: serde_json::Value = serde_json::from_str(&text).unwrap();
        edit(&mut v);
        std::fs::write(dir.join("episode.json"), v.to_string()).unwrap();
        dir.to_string_lossy().to_string()
    }

    /// A copy of the shipped token set in `name`, then `edit`ed.
    pub(crate) fn tokens(&self, name: &str, edit: impl FnOnce(&Path)) -> String {
        let dir = self.0.join(name);
        std::fs::create_dir_all(&dir).unwrap();
        for entry in std::fs::read_dir(shipped().join("tokens")).unwrap() {
            let p = entry.unwrap().path();
            std::fs::copy(&p, dir.join(p.file_name().unwrap())).unwrap();
        }
        edit(&dir);
        dir.to_string_lossy().to_string()
    }

    /// An episode directory with small rendered walkthrough frames (3 of 16 x 12), `edit`ed.
    pub(crate) fn frames(&self, name: &str, edit: impl FnOnce(&Path)) -> String {
        let dir = self.0.join(name);
        let mut e = Episode::read(&first_episode()).unwrap();
        e.intrinsics = Intrinsics::with_fov(16, 12, 90.0);
        e.observation.frames_per_stage = 3;
        e.write(&dir).unwrap();
        let stage = dir.join(Stage::Walkthrough.dir_name());
        render_stage(&e, Stage::Walkthrough, 0.0)
            .write(&stage)
            .unwrap();
        edit(&stage);
        dir.to_string_lossy().to_string()
    }

    /// fit-gmm's input: 40 points in 2 scenes of 2 components, then `edit`ed.
    fn points(
        &self,
        name: &str,
        edit: impl FnOnce(&mut Vec<f32>, &mut Vec<u32>, &mut Vec<u32>),
    ) -> String {
        let dir = self.0.join(name);
        std::fs::create_dir_all(&dir).unwrap();
        let mut pts: Vec<f32> = (0..120).map(|i| ((i * 37 % 101) as f32) * 0.01).collect();
        let mut scene: Vec<u32> = (0..40).map(|i| (i >= 20) as u32).collect();
        let mut labels: Vec<u32> = (0..40).map(|i| i % 2).collect();
        edit(&mut pts, &mut scene, &mut labels);
        npy::write(&dir.join("points.npy"), &[pts.len() / 3, 3], &pts).unwrap();
        npy::write(&dir.join("scene.npy"), &[scene.len()], &scene).unwrap();
        npy::write(&dir.join("labels.npy"), &[labels.len()], &labels).unwrap();
        dir.to_string_lossy().to_string()
    }
}

impl Drop for Scratch {
    fn drop(&mut self) {
        let _ = std::fs::remove_dir_all(&self.0);
    }
}

pub(crate) fn args(a: &[&str]) -> Vec<String> {
    a.iter().map(|s| s.to_string()).collect()
}

/// An .npy file whose header states `shape` over the data of `like` (same dtype).
fn with_header_shape(like: &Path, shape: &str) {
    let bytes = std::fs::read(like).unwrap();
    let header_len = u16::from_le_bytes([bytes[8], bytes[9]]) as usize;
    let data = &bytes[10 + header_len..];
    let mut header = format!("{{'descr': '<f4', 'fortran_order': False, 'shape': ({shape}), }}");
    while (10 + header.len() + 1) % 64 != 0 {
        header.push(' ');
    }
    header.push('\n');
    let mut out = b"\x93NUMPY\x01\x00".to_vec();
    out.extend_from_slice(&(header.len() as u16).to_le_bytes());
    out.extend_from_slice(header.as_bytes());
    out.extend_from_slice(data);
    std::fs::write(like, out).unwrap();
}

#[test]
fn hostile_files_are_refused_naming_the_file_the_field_and_the_value() {
    let s = Scratch::new("files");
    let out = s.path("out");
    let png = s.path("x.png");
    let ply = s.path("x.ply");

    // episode.json
    for (name, edit, expect) in [
        ("width 0", "width", "0 x 224 pixels"),
        ("width 1e5", "huge", "100000 x 100000 pixels"),
        ("focal", "fx", "fx -3"),
        ("room", "room", "room.size [1000000.0, 1000000.0]"),
        ("moved", "moved", "moved: 1000000"),
        ("type", "type", "invalid type: string \"wide\""),
    ] {
        let ep = s.episode(name, |v| match edit {
            "width" => v["intrinsics"]["width"] = 0.into(),
            "huge" => {
                v["intrinsics"]["width"] = 100_000.into();
                v["intrinsics"]["height"] = 100_000.into();
            }
            "fx" => v["intrinsics"]["fx"] = (-3.0).into(),
            "room" => v["room"]["size"] = serde_json::json!([1e6, 1e6]),
            "moved" => v["moved"] = serde_json::json!([1_000_000]),
            _ => v["intrinsics"]["width"] = "wide".into(),
        });
        let dir = Path::new(&ep)
            .parent()
            .unwrap()
            .to_string_lossy()
            .to_string();
        for cmd in [
            args(&["show", &ep, "--out", &png]),
            args(&["export-ply", &ep, "--out", &ply]),
            args(&["perceive", "--episodes", &dir, "--out", &out]),
        ] {
            refused(name, &cmd, &["e/episode.json", expect]);
        }
    }

    // Token sets: an .npy shape that overflows, meta.json out of its domains.
    let overflow = s.tokens("overflow", |d| {
        with_header_shape(&d.join("query.npy"), "4611686018427387904, 4, 24")
    });
    let weights = shipped()
        .join("pointer.safetensors")
        .to_string_lossy()
        .to_string();
    for cmd in [
        args(&[
            "sample",
            "--weights",
            &weights,
            "--batch",
            &overflow,
            "--out",
            &out,
        ]),
        args(&[
            "train",
            "--data",
            &overflow,
            "--val",
            &overflow,
            "--out",
            &s.path("w.safetensors"),
        ]),
    ] {
        refused(
            "npy overflow",
            &cmd,
            &["query.npy", "shape [4611686018427387904, 4, 24]"],
        );
    }
    for (name, key, value, expect) in [
        (
            "meta version",
            "version",
            serde_json::json!(99),
            "version 99",
        ),
        (
            "meta scale",
            "position_scale",
            serde_json::json!(-1.0),
            "position_scale -1",
        ),
    ] {
        let dir = s.tokens(name, |d| {
            let p = d.join("meta.json");
            let mut m: serde_json::Value =
                serde_json::from_str(&std::fs::read_to_string(&p).unwrap()).unwrap();
            m[key] = value;
            std::fs::write(&p, m.to_string()).unwrap();
        });
        let cmd = args(&[
            "sample",
            "--weights",
            &weights,
            "--batch",
            &dir,
            "--out",
            &out,
        ]);
        refused(name, &cmd, &["meta.json", expect]);
    }

    // Frames on disk: poses that are not rigid, a depth of another length or resolution.
    let poses = |edit: fn(&mut [f32])| {
        move |d: &Path| {
            let mut p = npy::read_f32(&d.join("poses.npy"), 3).unwrap();
            edit(&mut p.data[..16]);
            npy::write(&d.join("poses.npy"), &p.shape, &p.data).unwrap();
        }
    };
    let depth = |keep_frames: usize, keep_rows: usize| {
        move |d: &Path| {
            let p = npy::read_f32(&d.join("depth.npy"), 3).unwrap();
            let (h, w) = (p.shape[1], p.shape[2]);
            let data: Vec<f32> = (0..keep_frames)
                .flat_map(|f| p.data[f * h * w..][..keep_rows * w].to_vec())
                .collect();
            npy::write(&d.join("depth.npy"), &[keep_frames, keep_rows, w], &data).unwrap();
        }
    };
    for (name, dir, expect) in [
        (
            "shear",
            s.frames("shear", poses(|m| m[1] = 0.5)),
            &["poses.npy", "frame 0: not a rotation"][..],
        ),
        (
            "reflection",
            s.frames(
                "reflection",
                poses(|m| {
                    m[0] = -m[0];
                    m[4] = -m[4];
                    m[8] = -m[8];
                }),
            ),
            &["poses.npy", "a reflection"],
        ),
        (
            "last row",
            s.frames("last row", poses(|m| m[12] = 1.0)),
            &["poses.npy", "last row"],
        ),
        (
            "short depth",
            s.frames("short depth", depth(2, 12)),
            &["depth.npy", "shape [2, 12, 16], expected [3, 12, 16]"],
        ),
        (
            "depth rows",
            s.frames("depth rows", depth(3, 11)),
            &["depth.npy", "shape [3, 11, 16], expected [3, 12, 16]"],
        ),
    ] {
        refused(name, &args(&["export-ply", &dir, "--out", &ply]), expect);
    }

    // fit-gmm: sizes read from the input, points that would overflow, settings.
    for (name, dir, expect) in [
        (
            "huge label",
            s.points("huge label", |_, _, l| l[0] = 4_000_000_000),
            "labels.npy: label 4000000000",
        ),
        (
            "huge scene",
            s.points("huge scene", |_, sc, _| sc[39] = 4_000_000_000),
            "scene.npy: scene id 4000000000",
        ),
        (
            "3e38",
            s.points("3e38", |p, _, _| p[9] = 3e38),
            "points.npy: point 3 is [3e38",
        ),
        (
            "NaN point",
            s.points("NaN point", |p, _, _| p[9] = f32::NAN),
            "points.npy: element 9 is NaN",
        ),
        (
            "unsorted",
            s.points("unsorted", |_, sc, _| sc[0] = 1),
            "scene.npy: not sorted",
        ),
        (
            "short scene",
            s.points("short scene", |_, sc, _| {
                sc.pop();
            }),
            "scene.npy: 39 entries",
        ),
    ] {
        refused(
            name,
            &args(&["fit-gmm", "--input", &dir, "--out", &out]),
            &[expect],
        );
    }
}

#[test]
fn absurd_arguments_are_refused_naming_the_argument_and_the_value() {
    let s = Scratch::new("arguments");
    let data = shipped();
    let (weights, tokens, episodes) = (
        data.join("pointer.safetensors")
            .to_string_lossy()
            .to_string(),
        data.join("tokens").to_string_lossy().to_string(),
        data.join("episodes").to_string_lossy().to_string(),
    );
    let out = s.path("out");
    let w = s.path("run/w.safetensors");
    let degenerate = s.points("degenerate", |p, _, _| p.iter_mut().for_each(|x| *x = 0.0));
    let sample = |extra: &[&str]| {
        let mut a = args(&[
            "sample",
            "--weights",
            &weights,
            "--batch",
            &tokens,
            "--out",
            &out,
        ]);
        a.extend(args(extra));
        a
    };
    let train = |extra: &[&str]| {
        let mut a = args(&["train", "--data", &tokens, "--val", &tokens, "--out", &w]);
        a.extend(args(extra));
        a
    };
    let eval = |extra: &[&str]| {
        let mut a = args(&["eval", "--episodes", &episodes, "--limit", "1"]);
        a.extend(args(extra));
        a
    };
    let cases: Vec<(Vec<String>, &str)> = vec![
        (
            args(&["schedule", "--timesteps", "4000000000"]),
            "3 to 100000 timesteps, got 4000000000",
        ),
        (
            args(&["schedule", "--max-var=-1"]),
            "max_var must be a positive number, got -1",
        ),
        (sample(&["--chains", "100000000"]), "chains 100000000"),
        (sample(&["--eta", "NaN"]), "eta NaN"),
        (sample(&["--eta", "inf"]), "eta inf"),
        (sample(&["--sample-steps", "2"]), "sample steps 2"),
        (train(&["--steps", "0"]), "steps is 0"),
        (train(&["--lr", "NaN"]), "lr NaN"),
        (train(&["--batch", "0"]), "batch 0"),
        (train(&["--augment-sigma=-1"]), "augment sigma -1"),
        (
            args(&["gen", "--split", "val", "--episodes", "0", "--out", &out]),
            "--episodes 0",
        ),
        (
            args(&[
                "gen",
                "--split",
                "val",
                "--frames-per-stage",
                "0",
                "--out",
                &out,
            ]),
            "--frames-per-stage 0",
        ),
        (eval(&["--voxel", "0"]), "voxel 0"),
        (eval(&["--margin", "NaN"]), "margin NaN"),
        (eval(&["--depth-noise=-1"]), "depth noise -1"),
        (eval(&["--colour", "NaN"]), "colour NaN"),
        (eval(&["--min-points", "0"]), "min points 0"),
        (eval(&["--min-confidence", "2"]), "min confidence 2"),
        (eval(&["--pick-radius=-1"]), "pick radius -1"),
        (eval(&["--move-threshold", "inf"]), "move threshold inf"),
        (eval(&["--chains", "0"]), "chains 0"),
        (eval(&["--sample-steps", "0"]), "sample steps 0"),
        (eval(&["--batch", "0"]), "batch 0"),
        (
            eval(&["--condition", "depth=0.01", "--tokens", &tokens]),
            "leave out --tokens",
        ),
        (
            args(&["eval", "--episodes", &episodes, "--limit", "0"]),
            "--limit 0",
        ),
        (
            args(&[
                "perceive",
                "--episodes",
                &episodes,
                "--limit",
                "0",
                "--out",
                &out,
            ]),
            "--limit 0",
        ),
        (
            args(&[
                "fit-gmm",
                "--input",
                &degenerate,
                "--reg-covar",
                "0",
                "--out",
                &out,
            ]),
            "reg_covar 0",
        ),
        (
            args(&[
                "fit-gmm",
                "--input",
                &degenerate,
                "--reg-covar",
                "inf",
                "--out",
                &out,
            ]),
            "reg_covar inf",
        ),
        (
            args(&[
                "fit-gmm",
                "--input",
                &degenerate,
                "--tol",
                "NaN",
                "--out",
                &out,
            ]),
            "tol NaN",
        ),
        (
            args(&[
                "fit-gmm",
                "--input",
                &degenerate,
                "--max-iter",
                "0",
                "--out",
                &out,
            ]),
            "max_iter 0",
        ),
        (args(&["bench", "chains", "--chains", "0"]), "--chains 0"),
        (
            args(&["bench", "kernels", "--min-seconds", "NaN"]),
            "--min-seconds NaN",
        ),
        (args(&["bench", "fuzz", "--cases", "0"]), "--cases 0"),
    ];
    for (cmd, expect) in &cases {
        refused(expect, cmd, &[expect]);
    }
    // A degenerate cluster with a valid floor fits, with no NaN in what it writes.
    let (code, _, err) = unshuffle(&args(&["fit-gmm", "--input", &degenerate, "--out", &out]));
    assert_eq!(code, Some(0), "{err}");
    for (file, rank) in [
        ("weights.npy", 2),
        ("means.npy", 3),
        ("covariances.npy", 4),
        ("loglik.npy", 1),
    ] {
        let a = npy::read_f32(&Path::new(&out).join(file), rank).unwrap();
        assert!(a.data.iter().all(|x| x.is_finite()), "{file}");
    }
}

#[test]
fn runs_are_never_overwritten_or_resumed_across_settings() {
    let s = Scratch::new("runs");
    let tokens = shipped().join("tokens").to_string_lossy().to_string();
    let w = s.path("run/w.safetensors");
    let train = |extra: &[&str]| {
        let mut a = args(&["train", "--data", &tokens, "--val", &tokens, "--out", &w]);
        a.extend(args(&[
            "--steps",
            "2",
            "--checkpoint-every",
            "2",
            "--val-every",
            "2",
        ]));
        a.extend(args(extra));
        a
    };
    refused(
        "resume nothing",
        &train(&["--resume"]),
        &["w.opt.safetensors", "no checkpoint to resume"],
    );
    let (code, _, err) = unshuffle(&train(&[]));
    assert_eq!(code, Some(0), "{err}");
    refused(
        "overwrite",
        &train(&[]),
        &["already holds a run", "--force"],
    );
    refused(
        "other seed",
        &train(&["--resume", "--seed", "7"]),
        &["cannot resume", "seed: 0 in the checkpoint, 7 now"],
    );
    refused(
        "other model",
        &train(&["--resume", "--config", "paper"]),
        &["d: 128 in the checkpoint, 512 now"],
    );
    refused(
        "other batch",
        &train(&["--resume", "--batch", "3"]),
        &["batch: 64 in the checkpoint, 3 now"],
    );
    let other = s.tokens("other", |d| {
        let p = d.join("query.npy");
        let mut q = npy::read_f32(&p, 3).unwrap();
        q.data[0] += 1.0;
        npy::write(&p, &q.shape, &q.data).unwrap();
    });
    let mut cmd = train(&["--resume"]);
    cmd[2] = other;
    refused("other data", &cmd, &["training data: fingerprint"]);
    // A truncated checkpoint is named, not taken.
    let opt = s.0.join("run/w.opt.safetensors");
    let bytes = std::fs::read(&opt).unwrap();
    std::fs::write(&opt, &bytes[..bytes.len() / 2]).unwrap();
    refused("truncated", &train(&["--resume"]), &["w.opt.safetensors"]);
    // A directory of someone else's files is not replaced by an output.
    let foreign = s.0.join("foreign");
    std::fs::create_dir_all(&foreign).unwrap();
    std::fs::write(foreign.join("notes.txt"), "mine").unwrap();
    let foreign = foreign.to_string_lossy().to_string();
    refused(
        "foreign",
        &args(&[
            "gen",
            "--split",
            "val",
            "--episodes",
            "1",
            "--out",
            &foreign,
        ]),
        &["holds `notes.txt`"],
    );
    assert!(Path::new(&foreign).join("notes.txt").exists());
}
