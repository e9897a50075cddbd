//! Minimum-cost assignment (Kuhn-Munkres, in the shortest-augmenting-path form, O(n^2 m)) for
//! the baselines of SPEC section 8, with a "stay" option per query.

/// For an `n x m` cost matrix (n <= m, row-major), the column of each row in a minimum-cost
/// assignment of rows to distinct columns.
pub fn hungarian(cost: &[f64], n: usize, m: usize) -> Vec<usize> {
    assert!(
        n <= m && cost.len() == n * m,
        "hungarian needs n <= m and an n x m matrix"
    );
    // Potentials u (rows) and v (columns), 1-based with column 0 as the free start.
    let (mut u, mut v) = (vec![0.0; n + 1], vec![0.0; m + 1]);
    let mut row_of = vec![0usize; m + 1];
    let mut way = vec![0usize; m + 1];
    for i in 1..=n {
        row_of[0] = i;
        let mut j0 = 0;
        let mut min = vec![f64::INFINITY; m + 1];
        let mut used = vec![false; m + 1];
        loop {
            used[j0] = true;
            let i0 = row_of[j0];
            let (mut delta, mut j1) = (f64::INFINITY, 0);
            for j in 1..=m {
                if !used[j] {
                    let c = cost[(i0 - 1) * m + (j - 1)] - u[i0] - v[j];
                    if c < min[j] {
                        min[j] = c;
                        way[j] = j0;
                    }
                    if min[j] < delta {
                        delta = min[j];
                        j1 = j;
                    }
                }
            }
            for j in 0..=m {
                if used[j] {
                    u[row_of[j]] += delta;
                    v[j] -= delta;
                } else {
                    min[j] -= delta;
                }
            }
            j0 = j1;
            if row_of[j0] == 0 {
                break;
            }
        }
        loop {
            let j1 = way[j0];
            row_of[j0] = row_of[j1];
            j0 = j1;
            if j0 == 0 {
                break;
            }
        }
    }
    let mut col = vec![0; n];
    for j in 1..=m {
        if row_of[j] > 0 {
            col[row_of[j] - 1] = j - 1;
        }
    }
    col
}

/// Pairs `nq` queries with `nc` contexts at `cost[i * nc + j]`, each query free to stay at
/// `stay[i]` instead: `Some(j)` or `None` (stay) per query.
pub fn assign_with_stay(cost: &[f64], nq: usize, nc: usize, stay: &[f64]) -> Vec<Option<usize>> {
    // Columns: the contexts, then one stay column per query (only its own is allowed).
    let m = nc + nq;
    let big = 1e9;
    let mut full = vec![big; nq * m];
    for i in 0..nq {
        full[i * m..i * m + nc].copy_from_slice(&cost[i * nc..(i + 1) * nc]);
        full[i * m + nc + i] = stay[i];
    }
    hungarian(&full, nq, m)
        .into_iter()
        .map(|j| (j < nc).then_some(j))
        .collect()
}

#[cfg(test)]
mod tests {
    use super::*;

    fn brute(cost: &[f64], n: usize, m: usize) -> f64 {
        fn rec(cost: &[f64], n: usize, m: usize, i: usize, used: &mut Vec<bool>) -> f64 {
            if i == n {
                return 0.0;
            }
            let mut best = f64::INFINITY;
            for j in 0..m {
                if !used[j] {
                    used[j] = true;
                    best = best.min(cost[i * m + j] + rec(cost, n, m, i + 1, used));
                    used[j] = false;
                }
            }
            best
        }
        rec(cost, n, m, 0, &mut vec![false; m])
    }

    #[test]
    fn hungarian_finds_the_minimum_of_brute_force() {
        let mut draw = crate::rng::Draw::new(3, 3);
        for _ in 0..200 {
            let n = 1 + draw.index(5);
            let m = n + draw.index(3);
            let cost: Vec<f64> = (0..n * m).map(|_| draw.range(0.0, 10.0)).collect();
            let col = hungarian(&cost, n, m);
            let mut seen = col.clone();
            seen.sort();
            seen.dedup();
            assert_eq!(seen.len(), n, "columns repeat: {col:?}");
            let total: f64 = col.iter().enumerate().map(|(i, &j)| cost[i * m + j]).sum();
            assert!((total - brute(&cost, n, m)).abs() < 1e-9);
        }
    }

    #[test]
    fn staying_wins_when_every_partner_costs_more() {
        let cost = [0.5, 3.0, 3.0, 0.2];
        assert_eq!(
            assign_with_stay(&cost, 2, 2, &[1.0, 1.0]),
            vec![Some(0), Some(1)]
        );
        assert_eq!(
            assign_with_stay(&cost, 2, 2, &[0.1, 1.0]),
            vec![None, Some(1)]
        );
    }
}
