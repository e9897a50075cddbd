//! Shared test plumbing: the devices under test, fresh random inputs, error measures.

use rand::{rngs::StdRng, Rng, SeedableRng};
use std::process::Command;
use std::sync::OnceLock;
use unshuffle::scene::frames::StageFrames;
use unshuffle::{BackendKind, Device};

/// The software adapter with output poisoning on, or `None` (with the reason printed) where
/// lavapipe is missing. Under `CI=true` a missing adapter fails the test instead.
/// `UNSHUFFLE_TEST_GPU=1` puts the hardware adapter in its place (`benches/gpu.sh`): every
/// kernel test then holds the GPU against the native backend and the references.
pub fn fallback() -> Option<Device> {
    static DEVICE: OnceLock<Result<Device, String>> = OnceLock::new();
    let dev = DEVICE.get_or_init(|| {
        Device::open(wgpu_kind(), None)
            .inspect(|d| {
                d.set_poison(true);
                eprintln!("fallback adapter: {}", d.describe());
            })
            .map_err(|e| e.to_string())
    });
    match dev {
        Ok(d) => Some(d.clone()),
        Err(e) if std::env::var("CI").is_ok_and(|v| v == "true") => {
            panic!("CI=true needs the software adapter: {e}")
        }
        Err(e) => {
            eprintln!("skipped: {e}");
            None
        }
    }
}

/// The adapter the WGSL tests run on: the software one, or the hardware GPU under
/// `UNSHUFFLE_TEST_GPU=1`.
fn wgpu_kind() -> BackendKind {
    if std::env::var("UNSHUFFLE_TEST_GPU").is_ok_and(|v| v == "1") {
        BackendKind::Gpu
    } else {
        BackendKind::Fallback
    }
}

/// A fresh software-adapter device of its own (for tests that change device settings).
pub fn fresh_fallback() -> Option<Device> {
    fallback()?;
    let d = Device::open(wgpu_kind(), None).expect("second fallback device");
    d.set_poison(true);
    Some(d)
}

/// Frames of `depth` (frame-major, `h` x `w` each) at `poses`, black and of no object.
pub fn depth_frames(depth: Vec<f32>, poses: Vec<[[f32; 4]; 4]>, h: usize, w: usize) -> StageFrames {
    let n = poses.len() * h * w;
    assert_eq!(
        depth.len(),
        n,
        "depth for {} frames of {h} x {w}",
        poses.len()
    );
    StageFrames {
        frames: poses.len(),
        height: h,
        width: w,
        depth,
        rgb: vec![0; n * 3],
        ids: vec![0; n],
        poses,
    }
}

/// The native backend with output poisoning on.
pub fn cpu() -> Device {
    let d = Device::cpu();
    d.set_poison(true);
    d
}

/// A generator seeded afresh for every case; the seed is printed so a failure can be replayed
/// with `UNSHUFFLE_TEST_SEED`.
pub fn rng(case: &str) -> (StdRng, u64) {
    let seed = std::env::var("UNSHUFFLE_TEST_SEED")
        .ok()
        .and_then(|s| s.parse().ok())
        .unwrap_or_else(rand::random::<u64>);
    eprintln!("{case}: seed {seed}");
    (StdRng::seed_from_u64(seed), seed)
}

pub fn normal(rng: &mut StdRng, n: usize, scale: f32) -> Vec<f32> {
    (0..n)
        .map(|_| {
            // Box-Muller; tests need no more than a plausible spread of values.
            let u: f32 = rng.random_range(1e-7..1.0);
            let v: f32 = rng.random();
            scale * (-2.0 * u.ln()).sqrt() * (std::f32::consts::TAU * v).cos()
        })
        .collect()
}

/// ||got - want||_2 / ||scale||_2 (absolute when the scale is zero); infinite on a NaN.
pub fn rel_err(got: &[f32], want: &[f64], scale: &[f64]) -> f64 {
    assert_eq!(got.len(), want.len(), "output length");
    if got.iter().any(|v| !v.is_finite()) {
        return f64::INFINITY;
    }
    let num: f64 = got
        .iter()
        .zip(want)
        .map(|(&g, &w)| (g as f64 - w).powi(2))
        .sum::<f64>()
        .sqrt();
    let den: f64 = scale.iter().map(|w| w * w).sum::<f64>().sqrt();
    if den > 0.0 {
        num / den
    } else {
        num
    }
}

/// Relative error against the reference itself (ops that round once or normalise).
#[track_caller]
pub fn assert_close(what: &str, seed: u64, got: &[f32], want: &[f64], tol: f64) {
    assert_close_scaled(what, seed, got, want, want, tol)
}

/// Relative error against `scale`, the same op on the absolute values of its terms: a sum's
/// rounding error is bounded by its terms' magnitudes, not by the sum, which can cancel to
/// nearly zero (a 1x1 output of x w + b with x w ~ -b).
#[track_caller]
pub fn assert_close_scaled(
    what: &str,
    seed: u64,
    got: &[f32],
    want: &[f64],
    scale: &[f64],
    tol: f64,
) {
    let err = rel_err(got, want, scale);
    if let Some(i) = got.iter().position(|v| !v.is_finite()) {
        panic!(
            "{what} (seed {seed}): element {i} is {} (unwritten or overflow)",
            got[i]
        );
    }
    assert!(
        err <= tol,
        "{what} (seed {seed}): relative error {err:.3e} above {tol:.0e}"
    );
}

/// Runs the `unshuffle` binary on the native backend.
pub fn unshuffle(args: &[&str]) -> std::process::Output {
    Command::new(env!("CARGO_BIN_EXE_unshuffle"))
        .args(["--backend", "cpu"])
        .args(args)
        .output()
        .expect("run unshuffle")
}

/// Runs `unshuffle`, fails the test when it fails, and returns its stdout.
pub fn ok(args: &[&str]) -> String {
    let out = unshuffle(args);
    assert!(
        out.status.success(),
        "unshuffle {args:?} failed: {}",
        String::from_utf8_lossy(&out.stderr)
    );
    String::from_utf8(out.stdout).unwrap()
}
