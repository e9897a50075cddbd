//! layer_norm. Tolerance 1e-5 relative: two-pass f32 statistics over d <= 600 lose about
//! sqrt(d) * 6e-8. Rows with a common offset of 1000 (spread 1) keep that bound only because
//! the mean is summed over x - x[0]; a plain f32 sum would be off by ~1e-3 of the spread. Their
//! bound is 3e-5: a mean near 1000 is itself representable only to ulp(1000)/2 = 3e-5.

use crate::common::*;
use unshuffle::ops::norm::reference;
use unshuffle::Device;

fn check(dev: &Device, name: &str, rows: usize, d: usize, offset: f32, tol: f64) {
    let (mut rng, seed) = rng(&format!("layer_norm {name} {rows}x{d} offset {offset}"));
    let x: Vec<f32> = normal(&mut rng, rows * d, 1.0)
        .into_iter()
        .map(|v| v + offset)
        .collect();
    let g = normal(&mut rng, d, 1.0);
    let b = normal(&mut rng, d, 1.0);
    let y = dev
        .layer_norm(
            &dev.upload(&x, &[rows, d]).unwrap(),
            &dev.upload(&g, &[d]).unwrap(),
            &dev.upload(&b, &[d]).unwrap(),
            1e-5,
        )
        .unwrap();
    let got = dev.to_vec(&y).unwrap();
    let want = reference(&x, &g, &b, d, 1e-5);
    assert_close(
        &format!("layer_norm {name} {rows}x{d}"),
        seed,
        &got,
        &want,
        tol,
    );
}

fn all_cases(dev: &Device, name: &str) {
    for (rows, d) in [(1, 1), (3, 7), (16, 128), (50, 130), (9, 513), (300, 64)] {
        check(dev, name, rows, d, 0.0, 1e-5);
    }
    // A large common offset: a one-pass E[x^2] - E[x]^2 would lose every digit here.
    check(dev, name, 20, 256, 1000.0, 3e-5);
}

#[test]
fn layer_norm_cpu_matches_reference() {
    all_cases(&cpu(), "cpu");
}

#[test]
fn layer_norm_fallback_matches_reference() {
    if let Some(dev) = fallback() {
        all_cases(&dev, "fallback");
    }
}

#[test]
fn layer_norm_fallback_chunked() {
    let Some(dev) = fresh_fallback() else { return };
    dev.gpu().unwrap().set_max_binding(2048);
    check(&dev, "chunked", 77, 96, 0.0, 1e-5);
}
