//! Bounded work on any input (issue 31): `plan` on a shipped test episode's recording whose
//! poses or depths do not agree, or with thousands of frames, finishes within 20 s and 4 GB of
//! peak memory, with the warnings that say why; `sample` on a token set padded to thousands of
//! tokens likewise. Each case runs as a child process, its processor time and peak resident
//! memory (`/proc`'s utime + stime and VmHWM, polled) checked against the limits: 20 s on 2
//! cores is at most 40 processor-seconds, and processor time does not grow when the other
//! tests share the cores, as wall time does. Before the caps (README, "Bounded work") the
//! first case ran 267 s in 7.8 GB at 64 frames.

use crate::hostile::{first_episode, Scratch};
use crate::recorded::record;
use std::path::Path;
use std::process::Command;
use std::time::{Duration, Instant};
use unshuffle::io::npy;
use unshuffle::sim::episode::Episode;

/// Wall seconds on 2 cores, as processor-seconds; peak resident bytes.
const LIMIT_S: f64 = 20.0;
const LIMIT_CPU_S: f64 = 2.0 * LIMIT_S;
const LIMIT_BYTES: u64 = 4 << 30;
/// Linux's clock ticks a second, the unit of `/proc/PID/stat`'s times.
const TICKS: f64 = 100.0;

/// Runs the CLI (native backend) to its end: exit code, stderr, processor seconds, peak
/// resident bytes.
fn measured(args: &[&str]) -> (Option<i32>, String, f64, u64) {
    let t = Instant::now();
    let mut child = Command::new(env!("CARGO_BIN_EXE_unshuffle"))
        .args(["--backend", "cpu"])
        .args(args)
        .stdout(std::process::Stdio::null())
        .stderr(std::process::Stdio::piped())
        .spawn()
        .expect("run unshuffle");
    let proc = format!("/proc/{}", child.id());
    let (mut peak, mut ticks) = (0u64, 0u64);
    let code = loop {
        if let Ok(text) = std::fs::read_to_string(format!("{proc}/status")) {
            let hwm = text
                .lines()
                .find_map(|l| l.strip_prefix("VmHWM:"))
                .and_then(|v| v.trim().trim_end_matches("kB").trim().parse::<u64>().ok());
            peak = peak.max(hwm.unwrap_or(0) * 1024);
        }
        if let Ok(text) = std::fs::read_to_string(format!("{proc}/stat")) {
            // After the command's name (in parentheses): utime and stime are the 12th and 13th.
            let fields: Vec<&str> = text
                .rsplit(')')
                .next()
                .unwrap_or("")
                .split_whitespace()
                .collect();
            let at = |i: usize| {
                fields
                    .get(i)
                    .and_then(|v| v.parse::<u64>().ok())
                    .unwrap_or(0)
            };
            ticks = ticks.max(at(11) + at(12));
        }
        if let Some(s) = child.try_wait().unwrap() {
            break s.code();
        }
        assert!(
            t.elapsed().as_secs_f64() < 10.0 * LIMIT_S,
            "{args:?} still running after {} s",
            10.0 * LIMIT_S
        );
        std::thread::sleep(Duration::from_millis(20));
    };
    let mut err = String::new();
    std::io::Read::read_to_string(&mut child.stderr.take().unwrap(), &mut err).unwrap();
    (code, err, ticks as f64 / TICKS, peak)
}

/// Every frame of `stage` in the recording `dir` edited by `edit` (the poses `[F, 4, 4]` or
/// the depth `[F, H, W]`, as f32).
fn edit(dir: &Path, stage: &str, file: &str, edit: impl Fn(&mut [f32], usize)) {
    let path = dir.join(stage).join(file);
    let mut a = npy::read_f32(&path, 3).unwrap();
    let per = a.data.len() / a.shape[0];
    for (f, chunk) in a.data.chunks_mut(per).enumerate() {
        edit(chunk, f);
    }
    npy::write(&path, &a.shape, &a.data).unwrap();
}

/// Each of a stage's arrays (`depth`, `rgb`, `poses`) with every frame repeated `times` times
/// in place: a long recording of the same walk.
fn lengthen(dir: &Path, times: usize) {
    fn repeat<T: Copy>(a: npy::Array<T>, times: usize) -> (Vec<usize>, Vec<T>) {
        let per = a.data.len() / a.shape[0];
        let data = a
            .data
            .chunks(per)
            .flat_map(|f| std::iter::repeat_n(f, times).flatten().copied())
            .collect();
        let mut shape = a.shape;
        shape[0] *= times;
        (shape, data)
    }
    for s in ["walkthrough", "unshuffle"] {
        let d = dir.join(s);
        let (shape, data) = repeat(npy::read::<f32>(&d.join("depth.npy"), 3).unwrap(), times);
        npy::write(&d.join("depth.npy"), &shape, &data).unwrap();
        let (shape, data) = repeat(npy::read::<u8>(&d.join("rgb.npy"), 4).unwrap(), times);
        npy::write(&d.join("rgb.npy"), &shape, &data).unwrap();
        let (shape, data) = repeat(npy::read::<f32>(&d.join("poses.npy"), 3).unwrap(), times);
        npy::write(&d.join("poses.npy"), &shape, &data).unwrap();
    }
}

fn identical_poses(d: &Path) {
    for s in ["walkthrough", "unshuffle"] {
        let p0 = npy::read_f32(&d.join(s).join("poses.npy"), 3).unwrap().data[..16].to_vec();
        edit(d, s, "poses.npy", |p, _| p.copy_from_slice(&p0));
    }
}

/// A case: its name, what it does to the recording, `plan`'s extra arguments, and what its
/// warning says.
struct Case<'a> {
    name: &'a str,
    spoil: &'a dyn Fn(&Path),
    args: &'a [&'a str],
    says: &'a str,
}

#[test]
fn bad_recordings_plan_within_bounds_and_say_why() {
    let scratch = Scratch::new("bounded");
    let mut e = Episode::read(&first_episode()).unwrap();
    // Half the trajectory, so the test profile stays within the limits measured in release
    // at 64 frames (README).
    e.observation.frames_per_stage = 32;
    let misaligned = "look misaligned";
    let cases = [
        Case {
            name: "all poses identical",
            spoil: &identical_poses,
            args: &[],
            says: misaligned,
        },
        Case {
            name: "all poses identical, registered",
            spoil: &identical_poses,
            // Registration moves the poses apart, and the pieces are too many tokens.
            args: &["--register"],
            says: "the sampler gets the 16 largest",
        },
        Case {
            name: "the unshuffle depth in whole metres",
            spoil: &|d: &Path| {
                edit(d, "unshuffle", "depth.npy", |z, _| {
                    z.iter_mut().for_each(|v| *v = v.round())
                });
            },
            args: &[],
            says: misaligned,
        },
        Case {
            name: "each pose 5 cm and a few degrees off",
            spoil: &|d: &Path| {
                for (k, s) in ["walkthrough", "unshuffle"].iter().enumerate() {
                    edit(d, s, "poses.npy", |p, f| {
                        // A turn of 0.05 rad about y and 5 cm along x, alternating in sign
                        // along the walk and between the stages.
                        let sign = if (f + k) % 2 == 0 { 1.0f32 } else { -1.0 };
                        let (sn, cs) = (0.05f32 * sign).sin_cos();
                        for r in 0..3 {
                            let (x, z) = (p[r * 4], p[r * 4 + 2]);
                            p[r * 4] = cs * x + sn * z;
                            p[r * 4 + 2] = -sn * x + cs * z;
                        }
                        p[3] += 0.05 * sign;
                    });
                }
            },
            args: &[],
            says: misaligned,
        },
        // Before the frame budget: 23 s and 6.3 GB at 2048 frames; registration grew with
        // the square of the frames, over 90 s at 1024.
        Case {
            name: "2048 frames",
            spoil: &|d: &Path| lengthen(d, 64),
            args: &[],
            says: "perception keeps every 8th frame (256 of them)",
        },
        Case {
            name: "1024 frames, registered",
            spoil: &|d: &Path| lengthen(d, 32),
            args: &["--register"],
            says: "perception keeps every 4th frame (256 of them)",
        },
    ];
    let weights = crate::hostile::shipped().join("pointer.safetensors");
    for case in cases {
        let name = case.name;
        let dir = scratch.0.join(name.replace([' ', ','], "_"));
        record(&e, &dir);
        (case.spoil)(&dir);
        let p = |s: &str| dir.join(s).to_string_lossy().to_string();
        let out = p("plan.json");
        let mut args = vec![
            "plan".to_string(),
            "--walkthrough".into(),
            p("walkthrough"),
            "--unshuffle".into(),
            p("unshuffle"),
            "--intrinsics".into(),
            p("intrinsics.json"),
            "--openables".into(),
            p("openables.json"),
            "--weights".into(),
            weights.to_string_lossy().to_string(),
            "--out".into(),
            out.clone(),
        ];
        args.extend(case.args.iter().map(|a| a.to_string()));
        let args: Vec<&str> = args.iter().map(String::as_str).collect();
        let (code, err, cpu, peak) = measured(&args);
        assert_eq!(code, Some(0), "{name}: {err}");
        assert!(
            cpu > 0.0 && cpu < LIMIT_CPU_S && peak > 0 && peak < LIMIT_BYTES,
            "{name}: {cpu:.1} processor-seconds, {} MB peak",
            peak >> 20
        );
        assert!(err.contains(case.says), "{name}: no warning in {err}");
        assert!(Path::new(&out).exists(), "{name}: no plan");
        eprintln!("{name}: {cpu:.1} processor-seconds, {} MB peak", peak >> 20);
        // The long recordings are hundreds of MB: gone before the next is made.
        std::fs::remove_dir_all(&dir).unwrap();
    }
}

/// `sample` on the shipped token set padded from 5 query and 6 context tokens an episode to
/// 2048 of each (masked) samples what the unpadded set samples, bit for bit, within the
/// limits: its work follows the tokens some episode uses. Before, over 90 s.
#[test]
fn a_padded_token_set_samples_as_the_unpadded_one_within_bounds() {
    let scratch = Scratch::new("padded");
    let tokens = crate::hostile::shipped().join("tokens");
    let padded = scratch.0.join("padded");
    std::fs::create_dir_all(&padded).unwrap();
    std::fs::copy(tokens.join("meta.json"), padded.join("meta.json")).unwrap();
    const N: usize = 2048;
    // Each episode's rows of `per` values padded from `n` to `N` with `fill`.
    fn pad<T: Copy>(a: &npy::Array<T>, per: usize, fill: T) -> (Vec<usize>, Vec<T>) {
        let n = a.shape[1];
        let data = a
            .data
            .chunks(n * per)
            .flat_map(|e| {
                e.iter()
                    .copied()
                    .chain(std::iter::repeat_n(fill, (N - n) * per))
            })
            .collect();
        let mut shape = a.shape.clone();
        shape[1] = N;
        (shape, data)
    }
    let token = unshuffle::tokens::TOKEN;
    for (file, per) in [("query", token), ("context", token), ("target", 10)] {
        let a = npy::read::<f32>(&tokens.join(format!("{file}.npy")), 3).unwrap();
        let (shape, data) = pad(&a, per, 0.0);
        npy::write(&padded.join(format!("{file}.npy")), &shape, &data).unwrap();
    }
    for file in ["query_mask", "context_mask"] {
        let a = npy::read::<u8>(&tokens.join(format!("{file}.npy")), 2).unwrap();
        let (shape, data) = pad(&a, 1, 0);
        npy::write(&padded.join(format!("{file}.npy")), &shape, &data).unwrap();
    }
    let pair = npy::read::<i32>(&tokens.join("pair.npy"), 2).unwrap();
    let (shape, data) = pad(&pair, 1, -1);
    npy::write(&padded.join("pair.npy"), &shape, &data).unwrap();
    // Points: [B, Nq + Nc, P, 3], the query's and the context's padded each.
    let points = npy::read::<f32>(&tokens.join("points.npy"), 4).unwrap();
    let (nq, nc) = (5, 6);
    let per = points.shape[2] * 3;
    assert_eq!(points.shape[1], nq + nc);
    let data: Vec<f32> = points
        .data
        .chunks((nq + nc) * per)
        .flat_map(|e| {
            let (q, c) = e.split_at(nq * per);
            let zeros = |n: usize| std::iter::repeat_n(0.0, (N - n) * per);
            q.iter()
                .copied()
                .chain(zeros(nq))
                .chain(c.iter().copied())
                .chain(zeros(nc))
        })
        .collect();
    let shape = [points.shape[0], 2 * N, points.shape[2], 3];
    npy::write(&padded.join("points.npy"), &shape, &data).unwrap();

    let weights = crate::hostile::shipped().join("pointer.safetensors");
    let sample = |batch: &Path, out: &Path| {
        measured(&[
            "sample",
            "--weights",
            &weights.to_string_lossy(),
            "--batch",
            &batch.to_string_lossy(),
            "--sample-steps",
            "10",
            "--chains",
            "16",
            "--seed",
            "3",
            "--out",
            &out.to_string_lossy(),
        ])
    };
    let (a, b) = (scratch.0.join("a"), scratch.0.join("b"));
    let (code, err, _, _) = sample(&tokens, &a);
    assert_eq!(code, Some(0), "{err}");
    let (code, err, cpu, peak) = sample(&padded, &b);
    assert_eq!(code, Some(0), "{err}");
    assert!(
        cpu < LIMIT_CPU_S && peak < LIMIT_BYTES,
        "{cpu:.1} processor-seconds, {} MB peak",
        peak >> 20
    );
    eprintln!(
        "padded to {N}: {cpu:.1} processor-seconds, {} MB peak",
        peak >> 20
    );
    // The real columns are the unpadded set's to the bit, the padding as masked tokens are.
    let x = |d: &Path, f: &str, rank| npy::read::<f32>(&d.join(f), rank).unwrap();
    let (x0, x0p) = (x(&a, "x0.npy", 4), x(&b, "x0.npy", 4));
    for (e, (r, p)) in x0
        .data
        .chunks(nq * 10)
        .zip(x0p.data.chunks(N * 10))
        .enumerate()
    {
        assert_eq!(r, &p[..nq * 10], "x0 of episode-chain {e}");
        assert!(p[nq * 10..].iter().all(|&v| v == 0.0), "x0 padding of {e}");
    }
    let (p, pp) = (x(&a, "assign.npy", 3), x(&b, "assign.npy", 3));
    for (r, row) in p.data.chunks(nc + 1).enumerate() {
        let (e, k) = (r / nq, r % nq);
        let prow = &pp.data[(e * N + k) * (N + 1)..][..N + 1];
        assert_eq!(
            &row[..nc],
            &prow[..nc],
            "assignment of episode {e} token {k}"
        );
        assert_eq!(row[nc], prow[N], "stay of episode {e} token {k}");
        assert!(prow[nc..N].iter().all(|&v| v == 0.0));
    }
}
