//! Backward passes of the native backend against central finite differences of the f64
//! references, on small random shapes. For a random cotangent r the loss is L = sum r * y;
//! each checked coordinate compares dL/dv from the backward pass with
//! (L(v + h) - L(v - h)) / 2h, h = 1e-2 (truncation O(h^2) ~ 1e-4 relative for these smooth
//! ops), to 2e-3 of the gradient's scale (its largest magnitude in the tensor).

use crate::common::*;
use rand::{rngs::StdRng, Rng};
use unshuffle::ops::{attention, linear, norm, rows};
use unshuffle::Activation;

const H: f32 = 1e-2;
const TOL: f64 = 2e-3;

fn dot(r: &[f32], y: &[f64]) -> f64 {
    r.iter().zip(y).map(|(&a, &b)| a as f64 * b).sum()
}

/// Checks `grad` (the backward pass's dL/dv) at 12 random coordinates of `v`.
fn check(
    what: &str,
    seed: u64,
    rng: &mut StdRng,
    v: &[f32],
    grad: &[f32],
    loss: &dyn Fn(&[f32]) -> f64,
) {
    assert_eq!(v.len(), grad.len(), "{what}: gradient length");
    let scale = grad.iter().fold(1e-6f32, |a, b| a.max(b.abs())) as f64;
    for _ in 0..12 {
        let i = rng.random_range(0..v.len());
        let (mut up, mut down) = (v.to_vec(), v.to_vec());
        up[i] += H;
        down[i] -= H;
        let fd = (loss(&up) - loss(&down)) / (up[i] as f64 - down[i] as f64);
        let err = (fd - grad[i] as f64).abs() / scale;
        assert!(err < TOL, "{what} (seed {seed}) coordinate {i}: backward {} vs fd {fd} ({err:.1e} of {scale:.2e})", grad[i]);
    }
}

#[test]
fn linear_backward_matches_finite_differences() {
    for act in [Activation::None, Activation::Gelu] {
        let (mut rng, seed) = rng(&format!("linear backward {act:?}"));
        let (m, n, k) = (7, 5, 9);
        let x = normal(&mut rng, m * k, 1.0);
        let w = normal(&mut rng, n * k, 0.5);
        let b = normal(&mut rng, n, 0.5);
        let r = normal(&mut rng, m * n, 1.0);
        let z: Vec<f32> = linear::reference(&x, &w, Some(&b), [m, n, k], Activation::None)
            .iter()
            .map(|&v| v as f32)
            .collect();
        let g = linear::backward(&x, &w, &z, &r, [m, n, k], act);
        let y = |x: &[f32], w: &[f32], b: &[f32]| {
            dot(&r, &linear::reference(x, w, Some(b), [m, n, k], act))
        };
        check("linear dx", seed, &mut rng, &x, &g.dx, &|v| y(v, &w, &b));
        check("linear dw", seed, &mut rng, &w, &g.dw, &|v| y(&x, v, &b));
        check("linear db", seed, &mut rng, &b, &g.db, &|v| y(&x, &w, v));
    }
}

#[test]
fn layer_norm_backward_matches_finite_differences() {
    let (mut rng, seed) = rng("layer_norm backward");
    let (rows, d) = (70, 13);
    let x = normal(&mut rng, rows * d, 1.0);
    let gamma = normal(&mut rng, d, 1.0);
    let beta = normal(&mut rng, d, 1.0);
    let r = normal(&mut rng, rows * d, 1.0);
    let g = norm::backward(&x, &gamma, &r, d, 1e-5);
    let y = |x: &[f32], g: &[f32], b: &[f32]| dot(&r, &norm::reference(x, g, b, d, 1e-5));
    check("layer_norm dx", seed, &mut rng, &x, &g.dx, &|v| {
        y(v, &gamma, &beta)
    });
    check(
        "layer_norm dgamma",
        seed,
        &mut rng,
        &gamma,
        &g.dgamma,
        &|v| y(&x, v, &beta),
    );
    check("layer_norm dbeta", seed, &mut rng, &beta, &g.dbeta, &|v| {
        y(&x, &gamma, v)
    });
}

#[test]
fn attention_backward_matches_finite_differences() {
    let (mut rng, seed) = rng("attention backward");
    let dims = attention::Dims {
        batch: 3,
        tokens: 6,
        d: 8,
        heads: 2,
    };
    let qkv = normal(&mut rng, 3 * 6 * 24, 1.0);
    // Scene 0: all real; scene 1: two padded tokens; scene 2: a single real token.
    let mask: Vec<u32> = (0..18)
        .map(|i| match i / 6 {
            0 => 1,
            1 => (i % 6 < 4) as u32,
            _ => (i % 6 == 2) as u32,
        })
        .collect();
    let r = normal(&mut rng, 3 * 6 * 8, 1.0);
    let (g, none) = attention::backward(&qkv, &mask, &r, dims, None);
    assert!(none.is_none());
    check("attention dqkv", seed, &mut rng, &qkv, &g, &|v| {
        dot(&r, &attention::reference(v, &mask, dims, None))
    });
    // Padded tokens receive no gradient at all.
    for (i, &v) in g.iter().enumerate() {
        if mask[i / 24] == 0 {
            assert_eq!(v, 0.0, "padded token element {i} got a gradient");
        }
    }
    // With an additive bias on the logits [3, 2, 6, 6]: dqkv and the bias's own gradient.
    let bias = normal(&mut rng, 3 * 2 * 36, 1.0);
    let (g, d_bias) = attention::backward(&qkv, &mask, &r, dims, Some(&bias));
    let d_bias = d_bias.expect("a bias gradient");
    check("attention dqkv (biased)", seed, &mut rng, &qkv, &g, &|v| {
        dot(&r, &attention::reference(v, &mask, dims, Some(&bias)))
    });
    check("attention dbias", seed, &mut rng, &bias, &d_bias, &|v| {
        dot(&r, &attention::reference(&qkv, &mask, dims, Some(v)))
    });
    // Entries of a padded query or key get none.
    for (i, &v) in d_bias.iter().enumerate() {
        let (scene, q, k) = (i / 72, i / 6 % 6, i % 6);
        if mask[scene * 6 + q] == 0 || mask[scene * 6 + k] == 0 {
            assert_eq!(v, 0.0, "bias entry {i} of a padded token got a gradient");
        }
    }
}

#[test]
fn gather_backward_matches_finite_differences() {
    let (mut rng, seed) = rng("gather backward");
    let (rows, d) = (6, 4);
    let src = normal(&mut rng, rows * d, 1.0);
    let idx = [3u32, 0, 3, 9, 5];
    let r = normal(&mut rng, idx.len() * d, 1.0);
    let g = rows::gather_backward(&r, &idx, rows, d);
    check("gather dsrc", seed, &mut rng, &src, &g, &|v| {
        dot(&r, &rows::gather_reference(v, d, &idx))
    });
}

/// The attention backward's formulas in f64 (dV = P^T dO, dS = P (dP - rowsum(dP P)),
/// dq = dS k scale, dk = dS^T q scale), every element of every token.
fn attention_backward_f64(
    qkv: &[f32],
    mask: &[u32],
    dout: &[f32],
    dm: attention::Dims,
) -> Vec<f64> {
    let (n, d, heads) = (dm.tokens, dm.d, dm.heads);
    let dh = d / heads;
    let scale = 1.0 / (dh as f64).sqrt();
    let mut g = vec![0.0f64; qkv.len()];
    for b in 0..dm.batch {
        let x = |i: usize, c: usize| qkv[(b * n + i) * 3 * d + c] as f64;
        let keys: Vec<usize> = (0..n).filter(|&j| mask[b * n + j] != 0).collect();
        for h in 0..heads {
            for &i in &keys {
                let dot = |a: &dyn Fn(usize) -> f64, j: usize, part: usize| -> f64 {
                    (0..dh).map(|c| a(c) * x(j, part * d + h * dh + c)).sum()
                };
                let qi = |c: usize| x(i, h * dh + c);
                let doi = |c: usize| dout[(b * n + i) * d + h * dh + c] as f64;
                let s: Vec<f64> = keys.iter().map(|&j| dot(&qi, j, 1) * scale).collect();
                let max = s.iter().cloned().fold(f64::NEG_INFINITY, f64::max);
                let e: Vec<f64> = s.iter().map(|v| (v - max).exp()).collect();
                let total: f64 = e.iter().sum();
                let p: Vec<f64> = e.iter().map(|v| v / total).collect();
                let dp: Vec<f64> = keys.iter().map(|&j| dot(&doi, j, 2)).collect();
                let rowsum: f64 = p.iter().zip(&dp).map(|(a, b)| a * b).sum();
                for (t, &j) in keys.iter().enumerate() {
                    let ds = p[t] * (dp[t] - rowsum) * scale;
                    for c in 0..dh {
                        let row =
                            |tok: usize, part: usize| (b * n + tok) * 3 * d + part * d + h * dh + c;
                        g[row(i, 0)] += ds * x(j, d + h * dh + c);
                        g[row(j, 1)] += ds * qi(c);
                        g[row(j, 2)] += p[t] * doi(c);
                    }
                }
            }
        }
    }
    g
}

/// The native attention backward against its formulas in f64 on every element: key counts
/// past one block of 16 and not a multiple of it, head widths of 20 and 1, a scene of one
/// real token and one of none. Padded tokens get exactly zero. Tolerance: each gradient is a
/// sum of at most 37 products of f32 terms of order 1, so its f32 error is near 1e-6 of the
/// largest; 1e-4 of the largest leaves room and still fails a dropped or doubled term.
#[test]
fn attention_backward_matches_its_f64_formulas_on_odd_shapes() {
    let (mut rng, seed) = rng("attention backward f64");
    for (n, d, heads) in [(37, 60, 3), (19, 8, 8)] {
        let dims = attention::Dims {
            batch: 4,
            tokens: n,
            d,
            heads,
        };
        let qkv = normal(&mut rng, 4 * n * 3 * d, 1.0);
        // Scene 0: 21 real keys spread out; 1: all real; 2: one real; 3: none.
        let mask: Vec<u32> = (0..4 * n)
            .map(|t| match t / n {
                0 => (t % n % 7 != 3 && t % n < 25) as u32,
                1 => 1,
                2 => (t % n == n / 2) as u32,
                _ => 0,
            })
            .collect();
        let dout = normal(&mut rng, 4 * n * d, 1.0);
        let (got, _) = attention::backward(&qkv, &mask, &dout, dims, None);
        let want = attention_backward_f64(&qkv, &mask, &dout, dims);
        let largest = want.iter().fold(1e-30f64, |a, b| a.max(b.abs()));
        for (i, (&g, &w)) in got.iter().zip(&want).enumerate() {
            if mask[i / (3 * d)] == 0 {
                assert_eq!(g, 0.0, "padded token element {i} got a gradient");
            }
            let err = (g as f64 - w).abs() / largest;
            assert!(err < 1e-4, "(seed {seed}) {n} tokens, d {d}, {heads} heads, element {i}: {g} vs {w} ({err:.1e} of {largest:.2e})");
        }
    }
}
