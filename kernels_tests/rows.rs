//! gather_rows / scatter_rows: copies, so the results must be exact.

use crate::common::*;
use rand::Rng;
use unshuffle::ops::rows::{gather_reference, scatter_reference};
use unshuffle::Device;

fn check(dev: &Device, name: &str, rows: usize, d: usize, m: usize) {
    let (mut rng, seed) = rng(&format!("rows {name} {rows}x{d} m={m}"));
    let src = normal(&mut rng, rows * d, 1.0);
    // Gather: any index, some past the end (zero rows).
    let idx: Vec<u32> = (0..m)
        .map(|_| rng.random_range(0..rows as u32 + 3))
        .collect();
    let out = dev
        .gather_rows(
            &dev.upload(&src, &[rows, d]).unwrap(),
            &dev.upload(&idx, &[m]).unwrap(),
        )
        .unwrap();
    assert_close(
        &format!("gather {name}"),
        seed,
        &dev.to_vec(&out).unwrap(),
        &gather_reference(&src, d, &idx),
        0.0,
    );
    // Scatter: distinct targets into `rows` rows, plus one dropped (past the end).
    let mut targets: Vec<u32> = (0..rows as u32).collect();
    for i in (1..targets.len()).rev() {
        targets.swap(i, rng.random_range(0..=i));
    }
    let mut tidx: Vec<u32> = targets.into_iter().take(m.min(rows)).collect();
    tidx.push(rows as u32 + 5);
    let ms = tidx.len();
    let ssrc = normal(&mut rng, ms * d, 1.0);
    let out = dev
        .scatter_rows(
            &dev.upload(&ssrc, &[ms, d]).unwrap(),
            &dev.upload(&tidx, &[ms]).unwrap(),
            rows,
        )
        .unwrap();
    assert_close(
        &format!("scatter {name}"),
        seed,
        &dev.to_vec(&out).unwrap(),
        &scatter_reference(&ssrc, d, &tidx, rows),
        0.0,
    );
}

fn all_cases(dev: &Device, name: &str) {
    for (rows, d, m) in [(1, 1, 1), (10, 3, 7), (64, 128, 100), (300, 24, 257)] {
        check(dev, name, rows, d, m);
    }
}

#[test]
fn rows_cpu_match_reference() {
    all_cases(&cpu(), "cpu");
}

#[test]
fn rows_fallback_match_reference() {
    if let Some(dev) = fallback() {
        all_cases(&dev, "fallback");
    }
}

/// Two source rows for one destination row are an error on every backend (the GPU's threads
/// would race); indices past the end may repeat (their rows are dropped).
#[test]
fn scatter_rejects_repeated_indices_on_every_backend() {
    for dev in std::iter::once(cpu()).chain(fallback()) {
        let src = dev.upload(&[1.0; 6], &[3, 2]).unwrap();
        let idx = dev.upload(&[1u32, 2, 1], &[3]).unwrap();
        let err = dev.scatter_rows(&src, &idx, 3).unwrap_err().to_string();
        assert!(
            err.contains("index 1 appears twice"),
            "{}: {err}",
            dev.describe()
        );
        let idx = dev.upload(&[5u32, 0, 5], &[3]).unwrap();
        let out = dev.scatter_rows(&src, &idx, 3).unwrap();
        assert_eq!(dev.to_vec(&out).unwrap(), [1.0, 1.0, 0.0, 0.0, 0.0, 0.0]);
    }
}
