//! gelu and add. GELU: 1e-5 relative (erfc fit 1.2e-7; in the tail x < -5 the f32 rounding of
//! exp's argument -x^2/2 gives up to x^2/2 * 6e-8 = 4e-6 on those elements); add: one rounding,
//! 1e-7.

use crate::common::*;
use unshuffle::ops::elementwise::{reference, Op};
use unshuffle::Device;

fn check(dev: &Device, name: &str, op: Op, n: usize) {
    let (mut rng, seed) = rng(&format!("{op:?} {name} {n}"));
    // Spread wide enough to reach GELU's saturated tails on both sides.
    let a = normal(&mut rng, n, 4.0);
    let b = normal(&mut rng, n, 4.0);
    let (at, bt) = (dev.upload(&a, &[n]).unwrap(), dev.upload(&b, &[n]).unwrap());
    let out = match op {
        Op::Gelu => dev.gelu(&at),
        Op::Add => dev.add(&at, &bt),
        Op::AddRow { .. } => unreachable!("see add_row_cases"),
    }
    .unwrap();
    let got = dev.to_vec(&out).unwrap();
    let want = reference(op, &a, Some(&b), 1);
    let tol = match op {
        Op::Gelu => 1e-5,
        _ => 1e-7,
    };
    assert_close(&format!("{op:?} {name} {n}"), seed, &got, &want, tol);
}

/// x + table[row] repeated: widths that do and do not divide 256, the last row of the table.
fn add_row_cases(dev: &Device, name: &str) {
    for (reps, m, rows) in [(1, 1, 1), (7, 33, 3), (100, 128, 5), (3, 1000, 2)] {
        let (mut rng, seed) = rng(&format!("add_row {name} {reps}x{m} of {rows} rows"));
        let x = normal(&mut rng, reps * m, 1.0);
        let table = normal(&mut rng, rows * m, 1.0);
        let out = dev
            .add_row(
                &dev.upload(&x, &[reps, m]).unwrap(),
                &dev.upload(&table, &[rows, m]).unwrap(),
                rows - 1,
            )
            .unwrap();
        let want = reference(Op::AddRow { row: rows - 1 }, &x, Some(&table), m);
        assert_close(
            &format!("add_row {name}"),
            seed,
            &dev.to_vec(&out).unwrap(),
            &want,
            1e-7,
        );
    }
}

fn all_cases(dev: &Device, name: &str) {
    for n in [1, 255, 256, 257, 1000, 65_537] {
        check(dev, name, Op::Gelu, n);
        check(dev, name, Op::Add, n);
    }
    add_row_cases(dev, name);
}

#[test]
fn elementwise_cpu_matches_reference() {
    all_cases(&cpu(), "cpu");
}

#[test]
fn elementwise_fallback_matches_reference() {
    if let Some(dev) = fallback() {
        all_cases(&dev, "fallback");
    }
}

#[test]
fn elementwise_fallback_chunked() {
    let Some(dev) = fresh_fallback() else { return };
    dev.gpu().unwrap().set_max_binding(1024);
    check(&dev, "chunked", Op::Add, 5000);
    check(&dev, "chunked", Op::Gelu, 3333);
    add_row_cases(&dev, "chunked");
}

#[test]
fn gelu_tails_keep_relative_accuracy() {
    // Far in the negative tail 1 + erf(x) cancels; the erfc form keeps the value's digits up
    // to the f32 rounding of exp's argument -x^2/2, a relative error of about x^2/2 * 6e-8.
    let xs = [-12.0f32, -8.0, -5.0, -3.0, -1e-3, 0.0, 1e-3, 3.0, 8.0];
    for x in xs {
        let got = unshuffle::ops::elementwise::gelu_f32(x) as f64;
        let want = unshuffle::ops::elementwise::gelu_f64(x as f64);
        let err = if want == 0.0 {
            got.abs()
        } else {
            ((got - want) / want).abs()
        };
        let tol = 1e-6 * (1.0 + (x * x) as f64);
        assert!(
            err < tol,
            "gelu({x}) = {got}, want {want}: relative error {err:.2e}"
        );
    }
}

#[test]
fn add_rejects_different_shapes() {
    let dev = cpu();
    let a = dev.upload(&[1.0; 6], &[2, 3]).unwrap();
    let b = dev.upload(&[1.0; 6], &[3, 2]).unwrap();
    assert!(dev.add(&a, &b).is_err());
}
