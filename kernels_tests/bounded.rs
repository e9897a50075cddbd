//! Bounded work on bad recordings (issue 31): `plan` on a shipped test episode's recording
//! whose poses or depths do not agree finishes within 20 s and 4 GB of peak memory, with the
//! warnings that say why. Each case runs as a child process, its processor time and peak
//! resident memory (`/proc`'s utime + stime and VmHWM, polled) checked against the limits:
//! 20 s on 2 cores is at most 40 processor-seconds, and processor time does not grow when the
//! other tests share the cores, as wall time does. Before the caps (README, "Bounded work")
//! the first case ran 267 s in 7.8 GB at 64 frames.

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

/// What a case does to a recording's directory.
type Spoil<'a> = &'a dyn Fn(&Path);

#[test]
fn bad_recordings_plan_within_bounds_and_say_why() {
    let scratch = Scratch::new("bounded");
    let mut e = Episode::read(&first_episode()).unwrap();
    // Half the trajectory, so the test profile stays within the limits measured in release
    // at 64 frames (README).
    e.observation.frames_per_stage = 32;
    let cases: [(&str, Spoil); 3] = [
        ("all poses identical", &|d: &Path| {
            for s in ["walkthrough", "unshuffle"] {
                let p0 =
                    npy::read_f32(&d.join(s).join("poses.npy"), 3).unwrap().data[..16].to_vec();
                edit(d, s, "poses.npy", |p, _| p.copy_from_slice(&p0));
            }
        }),
        ("the unshuffle depth in whole metres", &|d: &Path| {
            edit(d, "unshuffle", "depth.npy", |z, _| {
                z.iter_mut().for_each(|v| *v = v.round())
            });
        }),
        ("each pose 5 cm and a few degrees off", &|d: &Path| {
            for (k, s) in ["walkthrough", "unshuffle"].iter().enumerate() {
                edit(d, s, "poses.npy", |p, f| {
                    // A turn of 0.05 rad about y and 5 cm along x, alternating in sign along
                    // the walk and between the stages.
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
        }),
    ];
    let weights = crate::hostile::shipped().join("pointer.safetensors");
    for (name, spoil) in cases {
        let dir = scratch.0.join(name.replace(' ', "_"));
        record(&e, &dir);
        spoil(&dir);
        let p = |s: &str| dir.join(s).to_string_lossy().to_string();
        let out = p("plan.json");
        let (code, err, cpu, peak) = measured(&[
            "plan",
            "--walkthrough",
            &p("walkthrough"),
            "--unshuffle",
            &p("unshuffle"),
            "--intrinsics",
            &p("intrinsics.json"),
            "--openables",
            &p("openables.json"),
            "--weights",
            &weights.to_string_lossy(),
            "--out",
            &out,
        ]);
        assert_eq!(code, Some(0), "{name}: {err}");
        assert!(
            cpu > 0.0 && cpu < LIMIT_CPU_S && peak > 0 && peak < LIMIT_BYTES,
            "{name}: {cpu:.1} processor-seconds, {} MB peak",
            peak >> 20
        );
        assert!(
            err.contains("look misaligned"),
            "{name}: no warning in {err}"
        );
        assert!(Path::new(&out).exists(), "{name}: no plan");
        eprintln!("{name}: {cpu:.1} processor-seconds, {} MB peak", peak >> 20);
    }
}
