//! Outputs that must never destroy what unshuffle did not write, crashed writers' temporaries,
//! and answers that used to be silently wrong (docs/reliability.md, "What a writer may
//! replace"), through the command line in a scratch directory. Every refusal is an exit 1
//! with a message naming the path and what it is, and every byte of the scratch directory is
//! the same afterwards.

use super::hostile::{args, refused, shipped, unshuffle, Scratch};
use std::collections::BTreeMap;
use std::path::{Path, PathBuf};
use std::process::Command;
use unshuffle::io::fingerprint::Fingerprint;
use unshuffle::io::npy;
use unshuffle::scene::camera::Intrinsics;
use unshuffle::scene::frames::Stage;
use unshuffle::sim::episode::Episode;
use unshuffle::sim::frames::render_stage;

/// Every entry under `root`: a file's fingerprint, or what the entry is.
fn snapshot(root: &Path) -> BTreeMap<PathBuf, String> {
    let mut out = BTreeMap::new();
    let mut stack = vec![root.to_path_buf()];
    while let Some(dir) = stack.pop() {
        for entry in std::fs::read_dir(&dir).unwrap() {
            let p = entry.unwrap().path();
            let meta = std::fs::symlink_metadata(&p).unwrap();
            let what = if meta.is_symlink() {
                format!("link to {}", std::fs::read_link(&p).unwrap().display())
            } else if meta.is_dir() {
                stack.push(p.clone());
                "directory".into()
            } else if meta.is_file() {
                Fingerprint::default().file(&p).unwrap().hex()
            } else {
                format!("special {:?}", meta.file_type())
            };
            out.insert(p, what);
        }
    }
    out
}

fn path(p: &Path) -> String {
    p.to_string_lossy().to_string()
}

fn weights() -> String {
    path(&shipped().join("pointer.safetensors"))
}

/// A copy of the shipped episodes `names` (all with none) into `dir`, their manifest too.
fn copy_episodes(dir: &Path, names: &[&str]) {
    let from = shipped().join("episodes");
    for e in Episode::list(&from).unwrap() {
        let name = e.file_name().unwrap().to_string_lossy().to_string();
        if names.is_empty() || names.contains(&name.as_str()) {
            std::fs::create_dir_all(dir.join(&name)).unwrap();
            std::fs::copy(e.join("episode.json"), dir.join(&name).join("episode.json")).unwrap();
        }
    }
}

/// Runs `cmd` through a shell (mkfifo, mknod, unshare); whether it succeeded.
fn sh(cmd: &str) -> bool {
    Command::new("sh")
        .args(["-c", cmd])
        .output()
        .is_ok_and(|o| o.status.success())
}

/// A recording of the first shipped episode at 16 x 12 pixels, 3 frames a stage:
/// `walkthrough/`, `unshuffle/`, `intrinsics.json`.
fn recording(dir: &Path) {
    let mut e = Episode::read(&shipped().join("episodes/test_000_00")).unwrap();
    e.intrinsics = Intrinsics::with_fov(16, 12, 90.0);
    e.observation.frames_per_stage = 3;
    for stage in [Stage::Walkthrough, Stage::Unshuffle] {
        render_stage(&e, stage, 0.0)
            .write(&dir.join(stage.dir_name()))
            .unwrap();
    }
    let k = serde_json::to_string(&e.intrinsics).unwrap();
    std::fs::write(dir.join("intrinsics.json"), k).unwrap();
}

fn plan_args(rec: &Path, out: &str) -> Vec<String> {
    args(&[
        "plan",
        "--walkthrough",
        &path(&rec.join("walkthrough")),
        "--unshuffle",
        &path(&rec.join("unshuffle")),
        "--intrinsics",
        &path(&rec.join("intrinsics.json")),
        "--weights",
        &weights(),
        "--chains",
        "1",
        "--sample-steps",
        "3",
        "--out",
        out,
    ])
}

#[test]
fn no_output_replaces_what_unshuffle_did_not_write() {
    let s = Scratch::new("outputs");
    let root = s.0.clone();
    // Files and directories unshuffle did not write, and inputs.
    std::fs::write(root.join("mine.txt"), "mine").unwrap();
    #[cfg(unix)]
    std::os::unix::fs::symlink(root.join("mine.txt"), root.join("link")).unwrap();
    let fifo = sh(&format!("mkfifo {}", s.path("fifo")));
    // A character device like /dev/null's, where this runs as root.
    let device = sh(&format!("mknod {} c 1 3", s.path("device")));
    std::fs::create_dir_all(root.join("repo/.git/objects")).unwrap();
    std::fs::create_dir_all(root.join("dirs/a/b")).unwrap();
    #[cfg(unix)]
    std::os::unix::fs::symlink(root.join("dirs"), root.join("to-dirs")).unwrap();
    copy_episodes(&root.join("e"), &["test_000_00", "test_001_00"]);
    std::fs::copy(
        shipped().join("episodes/.unshuffle-output.json"),
        root.join("e/.unshuffle-output.json"),
    )
    .unwrap();
    let t0 = s.tokens("t0", |_| {});
    let t1 = s.tokens("t1", |_| {});
    recording(&root.join("rec"));
    let ep = s.path("e/test_000_00");
    let before = snapshot(&root);

    // File outputs onto what is not a regular file.
    let mut specials = vec![("link", "symbolic link"), ("repo", "is a directory")];
    if fifo {
        specials.push(("fifo", "FIFO"));
    } else {
        eprintln!("no mkfifo here: the FIFO case is not run");
    }
    if device {
        specials.push(("device", "character device"));
    } else {
        eprintln!("mknod failed (not root?): the device case runs on /dev/null alone");
    }
    for (name, what) in &specials {
        let out = s.path(name);
        for cmd in [
            args(&["init", "--out", &out]),
            args(&["show", &ep, "--out", &out]),
            args(&["export-ply", &ep, "--out", &out]),
            plan_args(&root.join("rec"), &out),
        ] {
            refused(name, &cmd, &[&out, what]);
        }
    }
    refused(
        "/dev/null",
        &plan_args(&root.join("rec"), "/dev/null"),
        &["/dev/null", "character device"],
    );
    #[cfg(unix)]
    {
        use std::os::unix::fs::FileTypeExt;
        let t = std::fs::metadata("/dev/null").unwrap().file_type();
        assert!(t.is_char_device(), "/dev/null is no longer a device");
    }

    // A trailing slash does not make a link a directory.
    #[cfg(unix)]
    {
        let out = format!("{}/", s.path("to-dirs"));
        refused(
            "link/",
            &args(&["gen", "--split", "test", "--episodes", "1", "--out", &out]),
            &["symbolic link"],
        );
    }
    // Directory outputs onto directories unshuffle did not write: --force changes nothing.
    for (name, first) in [
        ("repo", "`.git`"),
        ("dirs", "`a`"),
        ("mine.txt", "is a file"),
    ] {
        let out = s.path(name);
        for force in [false, true] {
            let mut cmds = vec![
                args(&["gen", "--split", "test", "--episodes", "1", "--out", &out]),
                args(&["perceive", "--episodes", &s.path("e"), "--out", &out]),
                args(&[
                    "sample",
                    "--weights",
                    &weights(),
                    "--batch",
                    &t0,
                    "--out",
                    &out,
                ]),
                args(&["fit-gmm", "--input", &t0, "--out", &out]),
                args(&[
                    "eval",
                    "--episodes",
                    &s.path("e"),
                    "--weights",
                    &weights(),
                    "--dump",
                    &out,
                ]),
                args(&["merge", &t0, &t1, "--out", &out]),
            ];
            if force {
                cmds.iter_mut().for_each(|c| c.push("--force".into()));
            }
            for cmd in cmds {
                refused(name, &cmd, &[&out, first]);
            }
        }
    }

    // Another kind of unshuffle's output needs --force (checked, not run: the token set is an
    // input here).
    refused(
        "kind",
        &args(&["gen", "--split", "test", "--episodes", "1", "--out", &t0]),
        &["`tokens`", "--force"],
    );

    // The command's own inputs, and the inside of an unshuffle output.
    let json = format!("{ep}/episode.json");
    let rec = root.join("rec");
    for (name, cmd, expect) in [
        (
            "dump onto its episodes",
            args(&[
                "eval",
                "--episodes",
                &s.path("e"),
                "--limit",
                "2",
                "--weights",
                &weights(),
                "--dump",
                &s.path("e"),
                "--force",
            ]),
            "one of this command's inputs",
        ),
        (
            "dump holding its episodes",
            args(&[
                "eval",
                "--episodes",
                &s.path("e"),
                "--weights",
                &weights(),
                "--dump",
                &path(&root),
            ]),
            "one of this command's inputs",
        ),
        (
            "plan onto its depth",
            plan_args(&rec, &path(&rec.join("walkthrough/depth.npy"))),
            "one of this command's inputs",
        ),
        (
            "plan onto its intrinsics",
            plan_args(&rec, &path(&rec.join("intrinsics.json"))),
            "one of this command's inputs",
        ),
        (
            "export-ply onto its episode",
            args(&["export-ply", &ep, "--out", &json]),
            "one of this command's inputs",
        ),
        (
            "show onto its episode",
            args(&["show", &ep, "--out", &json]),
            "one of this command's inputs",
        ),
        (
            "init onto an episode",
            args(&["init", "--out", &json]),
            "a directory unshuffle wrote as one output",
        ),
        (
            "merge into a shard",
            args(&["merge", &t0, &t1, "--out", &format!("{t0}/query.npy")]),
            "one of this command's inputs",
        ),
        (
            "merge beside a shard's files",
            args(&["merge", &t0, &t1, "--out", &format!("{t0}/merged")]),
            "lies inside",
        ),
    ] {
        refused(name, &cmd, &[expect]);
    }

    // Nothing above changed a byte or left a lock or temporary anywhere.
    assert_eq!(snapshot(&root), before);
    assert!(!Path::new(&t0).join(".query.npy.lock").exists());
}

#[test]
fn eval_dumps_are_locked_whole_and_a_crashed_ones_temporaries_are_swept() {
    let s = Scratch::new("dumps");
    let e = s.0.join("e");
    copy_episodes(&e, &["test_000_00", "test_001_00"]);
    let dump = |out: &str, extra: &[&str]| {
        let mut a = args(&[
            "eval",
            "--episodes",
            &path(&e),
            "--weights",
            &weights(),
            "--method",
            "km-geometry",
            "--method",
            "diffusion",
            "--chains",
            "1",
            "--sample-steps",
            "3",
            "--dump",
            out,
        ]);
        a.extend(extra.iter().map(|x| x.to_string()));
        a
    };
    // What a killed dump left (its own, whatever pid they name) and another output's.
    let d = s.path("d");
    std::fs::create_dir_all(s.0.join(".d.unshuffle-4194400-0.tmpdir/km_geometry")).unwrap();
    std::fs::write(s.0.join(".d.unshuffle-4194400-1.tmp"), "half").unwrap();
    std::fs::create_dir_all(s.0.join(".tokens.unshuffle-4194400-0.tmpdir")).unwrap();
    // While another run holds the dump's lock, a dump is refused at once.
    let held = unshuffle::io::OutputLock::beside(Path::new(&d)).unwrap();
    refused(
        "locked",
        &dump(&d, &[]),
        &["another unshuffle run", ".d.lock"],
    );
    drop(held);
    // Four dumps into one directory at once: each finishes whole or is refused at once.
    let children: Vec<_> = (0..4)
        .map(|_| {
            Command::new(env!("CARGO_BIN_EXE_unshuffle"))
                .args(["--backend", "cpu"])
                .args(dump(&d, &[]))
                .stdout(std::process::Stdio::piped())
                .stderr(std::process::Stdio::piped())
                .spawn()
                .unwrap()
        })
        .collect();
    let runs: Vec<_> = children
        .into_iter()
        .map(|c| c.wait_with_output().unwrap())
        .collect();
    let mut ok = 0;
    for r in &runs {
        let err = String::from_utf8_lossy(&r.stderr);
        match r.status.code() {
            Some(0) => ok += 1,
            Some(1) => assert!(err.contains("another unshuffle run"), "{err}"),
            c => panic!("exit {c:?}: {err}"),
        }
    }
    assert!(ok >= 1, "no dump finished");
    assert!(!s.0.join(".d.unshuffle-4194400-0.tmpdir").exists());
    assert!(!s.0.join(".d.unshuffle-4194400-1.tmp").exists());
    assert!(
        s.0.join(".tokens.unshuffle-4194400-0.tmpdir").exists(),
        "another output's temporary was removed"
    );
    let manifest = std::fs::read_to_string(s.0.join("d/.unshuffle-output.json")).unwrap();
    assert!(
        manifest.contains("eval-dump") && manifest.contains("rows.json"),
        "{manifest}"
    );
    // A dump replaces a dump; the merge of one dump is its table.
    let (code, _, err) = unshuffle(&dump(&d, &[]));
    assert_eq!(code, Some(0), "{err}");
    let (code, out, err) = unshuffle(&args(&["merge", &d]));
    assert_eq!(code, Some(0), "{err}");
    assert!(out.contains("2 episodes from 1 dumps"), "{out}");

    // Shards of one run merge; shards of runs with other settings or episodes do not.
    let a = s.path("a");
    let b = s.path("b");
    let other = s.path("other");
    for (out, extra) in [
        (&a, vec!["--limit", "1"]),
        (&b, vec!["--skip", "1", "--limit", "1"]),
        (&other, vec!["--skip", "1", "--limit", "1", "--chains", "2"]),
    ] {
        let (code, _, err) = unshuffle(&dump(out, &extra));
        assert_eq!(code, Some(0), "{err}");
    }
    let (code, out, err) = unshuffle(&args(&["merge", &a, &b]));
    assert_eq!(code, Some(0), "{err}");
    assert!(out.contains("2 episodes from 2 dumps"), "{out}");
    refused(
        "chains",
        &args(&["merge", &a, &other]),
        &["`chains` is [1,2] here but [1]", "rows.json"],
    );
    // The same episode ids in another directory of other episodes.
    let e3 = s.0.join("e3");
    copy_episodes(&e3, &["test_000_00", "test_001_00", "test_002_00"]);
    let mut c = dump(&s.path("c"), &["--skip", "1", "--limit", "1"]);
    c[2] = path(&e3);
    let (code, _, err) = unshuffle(&c);
    assert_eq!(code, Some(0), "{err}");
    refused(
        "episode set",
        &args(&["merge", &a, &s.path("c")]),
        &["`episode_set`"],
    );
}

#[test]
fn silent_wrong_answers_are_errors() {
    let s = Scratch::new("answers");
    // Depth with no valid sample: the stage's depth file is named.
    for (name, value) in [("negative", -1.0f32), ("zero", 0.0), ("nan", f32::NAN)] {
        let rec = s.0.join(name);
        recording(&rec);
        let depth = rec.join("unshuffle/depth.npy");
        let a = npy::read_f32(&depth, 3).unwrap();
        npy::write(&depth, &a.shape, &vec![value; a.data.len()]).unwrap();
        refused(
            name,
            &plan_args(&rec, &s.path(&format!("{name}.json"))),
            &["unshuffle/depth.npy", "valid (finite, above 0) in 0 of 576"],
        );
    }

    // export-ply of a stored stage without valid depth (it wrote a PLY of 0 points).
    let ep = s.frames("nodepth", |stage| {
        let depth = stage.join("depth.npy");
        let a = npy::read_f32(&depth, 3).unwrap();
        npy::write(&depth, &a.shape, &vec![f32::NAN; a.data.len()]).unwrap();
    });
    refused(
        "export-ply",
        &args(&["export-ply", &ep, "--out", &s.path("x.ply")]),
        &["walkthrough stage", "valid (finite, above 0) in 0 of 576"],
    );
    assert!(!s.0.join("x.ply").exists());

    // A token set perceived from other episodes that share the ids (twins), with the shipped
    // model's rule (v3 tokens are refused for it on their settings, before the ids).
    let a = s.0.join("a");
    copy_episodes(&a, &["test_000_00"]);
    let tok = s.path("tok");
    let (code, _, err) = unshuffle(&args(&[
        "perceive",
        "--episodes",
        &path(&a),
        "--out",
        &tok,
        "--rule",
        "v2",
    ]));
    assert_eq!(code, Some(0), "{err}");
    let twin = s.0.join("twin");
    copy_episodes(&twin, &["test_000_00"]);
    let json = twin.join("test_000_00/episode.json");
    let mut v: serde_json::Value =
        serde_json::from_str(&std::fs::read_to_string(&json).unwrap()).unwrap();
    v["objects"][0]["colour"] = serde_json::json!([0.1, 0.9, 0.1]);
    std::fs::write(&json, v.to_string()).unwrap();
    let eval = |episodes: &Path, tokens: &str| {
        args(&[
            "eval",
            "--episodes",
            &path(episodes),
            "--tokens",
            tokens,
            "--weights",
            &weights(),
            "--method",
            "km-geometry",
        ])
    };
    let (code, _, err) = unshuffle(&eval(&a, &tok));
    assert_eq!(code, Some(0), "{err}");
    refused(
        "twins",
        &eval(&twin, &tok),
        &["tok/meta.json", "perceived from another episode"],
    );
    // A set of version 2 has no fingerprints to hold against the episodes.
    let old = s.tokens("old", |d| {
        let meta = d.join("meta.json");
        let text = std::fs::read_to_string(&meta).unwrap();
        let mut m: serde_json::Value = serde_json::from_str(&text).unwrap();
        m["version"] = 2.into();
        for e in m["episodes"].as_array_mut().unwrap() {
            e.as_object_mut().unwrap().remove("fingerprint");
        }
        std::fs::write(&meta, m.to_string()).unwrap();
    });
    refused(
        "no fingerprint",
        &eval(&shipped().join("episodes"), &old),
        &["no fingerprint"],
    );

    // An episode id that would name a file outside the dump.
    for id in ["../../escaped", "/tmp/escaped", ".."] {
        let ep = s.episode(&format!("id{}", id.len()), |v| v["id"] = id.into());
        refused(
            id,
            &args(&["show", &ep, "--out", &s.path("x.png")]),
            &["an episode id is a plain name"],
        );
    }

    // More chains than the machine has memory for.
    if unshuffle::backend::memory::available().is_none() {
        eprintln!("the available memory cannot be read here: the memory case is not run");
        return;
    }
    let out = s.path("s");
    refused(
        "memory",
        &args(&[
            "sample",
            "--weights",
            &weights(),
            "--batch",
            &path(&shipped().join("tokens")),
            "--chains",
            "1048576",
            "--sample-steps",
            "3",
            "--out",
            &out,
        ]),
        &["1048576 chains needs about", "available"],
    );
    assert!(!Path::new(&out).exists());
}

/// A writer in another PID namespace (a container or Slurm job on a shared file system) keeps
/// its temporaries while other runs lock outputs beside it: nothing reads pids any more.
#[test]
fn a_writer_in_another_pid_namespace_keeps_its_temporaries() {
    if !sh("unshare --pid --fork --kill-child true") {
        eprintln!("unshare --pid is not available here (not root?): case not run");
        return;
    }
    let s = Scratch::new("namespace");
    let eps = s.path("eps");
    let bin = env!("CARGO_BIN_EXE_unshuffle");
    // A few processes first, so that the writer's pid in its namespace is one that may not
    // exist in ours.
    let mut gen = Command::new("unshare")
        .args(["--pid", "--fork", "--kill-child", "sh", "-c"])
        .arg(format!(
            "for i in 1 2 3 4 5 6; do true & done; wait; {bin} gen --split train --episodes 600 --out {eps}"
        ))
        .spawn()
        .unwrap();
    let t0 = std::time::Instant::now();
    let mut others = 0;
    while gen.try_wait().unwrap().is_none() && t0.elapsed().as_secs() < 120 {
        let (code, _, err) = unshuffle(&args(&["init", "--out", &s.path("w.safetensors")]));
        assert_eq!(code, Some(0), "{err}");
        others += 1;
    }
    assert!(gen.wait().unwrap().success(), "gen failed");
    let n = Episode::list(Path::new(&eps)).unwrap().len();
    assert_eq!(n, 600, "{others} runs beside it");
    eprintln!("{others} runs locked outputs beside the writer");
}
