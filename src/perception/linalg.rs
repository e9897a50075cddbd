//! The dense linear algebra of pose registration (`perception::register`): the Cholesky
//! solve of its normal equations (6 unknowns a frame: 768 for two stages of 64 frames, every
//! frame coupled with those that see what it sees, so the factor fills in: no sparse
//! ordering helps) and the eigen-decomposition of one frame's 6 x 6 block.

use rayon::prelude::*;

/// Columns factored together. The rows below a block subtract their products with the
/// block's rows over the columns already factored, then are multiplied by the inverse of the
/// block's factor: both are matrix products whose inner loop runs over `BLOCK` accumulators
/// a row, `ROWS` rows at once, so that each load of the right-hand panel feeds `ROWS`
/// multiply-adds. 3 x 16 accumulators are 12 of AVX2's 16 vector registers.
const BLOCK: usize = 16;
const ROWS: usize = 3;

/// Per row of `rows` (each n long, at most `ROWS` of them), the product of its entries from
/// column `from` on with `panel` (one panel row a column): `acc[i][t] = sum_k rows[i][from +
/// k] panel[k][t]`, k ascending. Compiled for AVX2 where the CPU has it; no fused
/// multiply-adds, so every CPU computes the same bits.
fn product(rows: &[f64], n: usize, from: usize, panel: &[[f64; BLOCK]]) -> [[f64; BLOCK]; ROWS] {
    #[inline(always)]
    fn body(rows: &[f64], n: usize, from: usize, panel: &[[f64; BLOCK]]) -> [[f64; BLOCK]; ROWS] {
        let m = rows.len() / n;
        let mut acc = [[0.0f64; BLOCK]; ROWS];
        if m == ROWS {
            for (k, p) in panel.iter().enumerate() {
                let r: [f64; ROWS] = std::array::from_fn(|i| rows[i * n + from + k]);
                for i in 0..ROWS {
                    for t in 0..BLOCK {
                        acc[i][t] += r[i] * p[t];
                    }
                }
            }
        } else {
            for (i, acc) in acc.iter_mut().enumerate().take(m) {
                for (k, p) in panel.iter().enumerate() {
                    let r = rows[i * n + from + k];
                    for t in 0..BLOCK {
                        acc[t] += r * p[t];
                    }
                }
            }
        }
        acc
    }
    #[cfg(target_arch = "x86_64")]
    {
        #[target_feature(enable = "avx2")]
        fn avx2(rows: &[f64], n: usize, from: usize, p: &[[f64; BLOCK]]) -> [[f64; BLOCK]; ROWS] {
            body(rows, n, from, p)
        }
        if crate::ops::isa::Isa::detect() != crate::ops::isa::Isa::Portable {
            // SAFETY: AVX2 was detected.
            return unsafe { avx2(rows, n, from, panel) };
        }
    }
    body(rows, n, from, panel)
}

/// Factors the diagonal block (rows `block`, columns j0.. j0 + nb, already updated by the
/// columns left of it) in place; returns the transpose of its factor's inverse, `None` if a
/// pivot is not positive.
fn factor(block: &mut [f64], n: usize, j0: usize, nb: usize) -> Option<Vec<[f64; BLOCK]>> {
    let mut l = [[0.0f64; BLOCK]; BLOCK];
    for t in 0..nb {
        let row = &mut block[t * n + j0..t * n + j0 + nb];
        for u in 0..t {
            let s: f64 = (0..u).map(|v| row[v] * l[u][v]).sum();
            row[u] = (row[u] - s) / l[u][u];
            l[t][u] = row[u];
        }
        let d = row[t] - (0..t).map(|v| row[v] * row[v]).sum::<f64>();
        if d.is_nan() || d <= 0.0 {
            return None;
        }
        row[t] = d.sqrt();
        l[t][t] = row[t];
    }
    // inverse_t[u][t] = (L^-1)[t][u], column by column of L^-1 (forward substitution).
    let mut inverse_t = vec![[0.0f64; BLOCK]; nb];
    for c in 0..nb {
        inverse_t[c][c] = 1.0 / l[c][c];
        for t in c + 1..nb {
            let s: f64 = (c..t).map(|u| l[t][u] * inverse_t[c][u]).sum();
            inverse_t[c][t] = -s / l[t][t];
        }
    }
    Some(inverse_t)
}

/// Solves the symmetric positive definite system `a x = b` in place of `b` (`a`: n x n,
/// row-major; its lower triangle is read and overwritten by the Cholesky factor L, its upper
/// triangle is scratch); `None` if `a` is not positive definite.
///
/// Blocked left-looking Cholesky: for each block of `BLOCK` columns the rows at and below it
/// are updated by the columns left of it, the diagonal block is factored, and the rows below
/// it (in parallel) are multiplied by the inverse of its factor. Every entry's sum runs in one
/// fixed order, so the result does not depend on the number of threads.
pub fn solve(a: &mut [f64], b: &mut [f64]) -> Option<()> {
    let n = b.len();
    assert_eq!(a.len(), n * n, "a is n x n");
    let update = |rows: &mut [f64], panel: &[[f64; BLOCK]], j0: usize, nb: usize| {
        let acc = product(rows, n, 0, panel);
        for (i, acc) in acc.iter().enumerate().take(rows.len() / n) {
            for t in 0..nb {
                rows[i * n + j0 + t] -= acc[t];
            }
        }
    };
    for j0 in (0..n).step_by(BLOCK) {
        let nb = BLOCK.min(n - j0);
        let (block, below) = a[j0 * n..].split_at_mut(nb * n);
        // The block's rows over the factored columns, transposed: panel[k][t] = L[j0 + t][k].
        let mut panel = vec![[0.0f64; BLOCK]; j0];
        for t in 0..nb {
            for (k, p) in panel.iter_mut().enumerate() {
                p[t] = block[t * n + k];
            }
        }
        for rows in block.chunks_mut(ROWS * n) {
            update(rows, &panel, j0, nb);
        }
        let inverse_t = factor(block, n, j0, nb)?;
        below.par_chunks_mut(ROWS * n).for_each(|rows| {
            update(rows, &panel, j0, nb);
            let solved = product(rows, n, j0, &inverse_t);
            for (i, solved) in solved.iter().enumerate().take(rows.len() / n) {
                rows[i * n + j0..i * n + j0 + nb].copy_from_slice(&solved[..nb]);
            }
        });
    }
    for i in 0..n {
        let s: f64 = (0..i).map(|k| a[i * n + k] * b[k]).sum();
        b[i] = (b[i] - s) / a[i * n + i];
    }
    for i in (0..n).rev() {
        b[i] /= a[i * n + i];
        for k in 0..i {
            b[k] -= a[i * n + k] * b[i];
        }
    }
    Some(())
}

/// Eigenvalues and unit eigenvectors (rows) of a symmetric 6 x 6 matrix (cyclic Jacobi).
pub fn eigen6(m: &[[f64; 6]; 6]) -> ([f64; 6], [[f64; 6]; 6]) {
    let mut a = *m;
    let mut v = [[0.0f64; 6]; 6];
    for i in 0..6 {
        v[i][i] = 1.0;
    }
    for _sweep in 0..30 {
        let off: f64 = (0..6)
            .flat_map(|i| (0..6).filter(move |&j| j != i).map(move |j| (i, j)))
            .map(|(i, j)| a[i][j] * a[i][j])
            .sum();
        if off < 1e-22 * (0..6).map(|i| a[i][i] * a[i][i]).sum::<f64>() {
            break;
        }
        for p in 0..6 {
            for q in p + 1..6 {
                if a[p][q] == 0.0 {
                    continue;
                }
                let theta = (a[q][q] - a[p][p]) / (2.0 * a[p][q]);
                let sign = if theta < 0.0 { -1.0 } else { 1.0 };
                let t = sign / (theta.abs() + (theta * theta + 1.0).sqrt());
                let c = 1.0 / (t * t + 1.0).sqrt();
                let s = t * c;
                for k in 0..6 {
                    let (akp, akq) = (a[k][p], a[k][q]);
                    a[k][p] = c * akp - s * akq;
                    a[k][q] = s * akp + c * akq;
                }
                for k in 0..6 {
                    let (apk, aqk) = (a[p][k], a[q][k]);
                    a[p][k] = c * apk - s * aqk;
                    a[q][k] = s * apk + c * aqk;
                }
                for k in 0..6 {
                    let (vpk, vqk) = (v[p][k], v[q][k]);
                    v[p][k] = c * vpk - s * vqk;
                    v[q][k] = s * vpk + c * vqk;
                }
            }
        }
    }
    (std::array::from_fn(|i| a[i][i]), v)
}

#[cfg(test)]
mod tests {
    use super::*;
    use crate::rng::Draw;

    /// A random symmetric positive definite n x n matrix (M M^T + I) and a right-hand side.
    fn system(n: usize, seed: u64) -> (Vec<f64>, Vec<f64>) {
        let mut draw = Draw::new(seed, 0);
        let m: Vec<f64> = (0..n * n).map(|_| draw.range(-1.0, 1.0)).collect();
        let a = (0..n * n)
            .map(|ij| {
                let (i, j) = (ij / n, ij % n);
                let dot: f64 = (0..n).map(|k| m[i * n + k] * m[j * n + k]).sum();
                dot + if i == j { 1.0 } else { 0.0 }
            })
            .collect();
        (a, (0..n).map(|_| draw.range(-1.0, 1.0)).collect())
    }

    /// Sizes below, at and between multiples of the block. Cholesky is backward stable: the
    /// residual is about n eps |A| |x|, and M M^T + I (M's entries in [-1, 1]) has eigenvalues
    /// from 1 to about 4n/3, so |x| <= |b| and the residual is near 1e-12 |b| at n = 100;
    /// 1e-9 leaves a wide margin and fails on any wrong entry of the factor.
    #[test]
    fn solves_spd_systems_of_any_size() {
        for (seed, n) in [1, 31, 32, 33, 77, 100].into_iter().enumerate() {
            let (a, b) = system(n, seed as u64);
            let (mut factor, mut x) = (a.clone(), b.clone());
            solve(&mut factor, &mut x).expect("positive definite");
            let scale = b.iter().fold(0.0f64, |m, v| m.max(v.abs()));
            for i in 0..n {
                let ax: f64 = (0..n).map(|k| a[i * n + k] * x[k]).sum();
                assert!(
                    (ax - b[i]).abs() <= 1e-9 * scale,
                    "n {n}, row {i}: {ax} vs {}",
                    b[i]
                );
            }
        }
    }

    #[test]
    fn refuses_a_matrix_that_is_not_positive_definite() {
        for n in [5, 40] {
            let (mut a, mut b) = system(n, 9);
            // Make the last diagonal entry negative: the last pivot then is too.
            a[n * n - 1] = -1.0;
            assert!(solve(&mut a, &mut b).is_none(), "n {n}");
        }
    }

    #[test]
    fn eigen_decomposition_reconstructs_the_matrix() {
        let m: [[f64; 6]; 6] = std::array::from_fn(|i| {
            std::array::from_fn(|j| {
                if i == j {
                    10.0 + i as f64
                } else {
                    1.0 / (1 + i + j) as f64
                }
            })
        });
        let (values, vectors) = eigen6(&m);
        for i in 0..6 {
            for j in 0..6 {
                let back: f64 = (0..6)
                    .map(|k| values[k] * vectors[k][i] * vectors[k][j])
                    .sum();
                assert!(
                    (back - m[i][j]).abs() < 1e-10,
                    "{i},{j}: {back} vs {}",
                    m[i][j]
                );
            }
        }
    }
}
