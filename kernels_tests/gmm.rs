//! Batched EM (SPEC section 4): the WGSL on the software adapter against the native twin and
//! the f64 reference, and the mixtures it recovers.

use crate::common::*;
use rand::Rng;
use unshuffle::perception::gmm::{fit, fit_native, scene_offsets, EmBatch, EmParams, Mixtures};

/// `scenes` scenes of `k`-component mixtures with ragged point counts (one scene with three
/// points, one without any), labels from the true components.
fn random_batch(
    rng: &mut rand::rngs::StdRng,
    scenes: usize,
    k: usize,
) -> (Vec<[f32; 3]>, Vec<usize>, Vec<u32>) {
    let (mut points, mut offsets, mut labels) = (Vec::new(), vec![0], Vec::new());
    for s in 0..scenes {
        let n = match s {
            1 => 3,
            2 => 0,
            _ => rng.random_range(20..400),
        };
        let ks = if n == 3 { 1 } else { rng.random_range(1..=k) };
        let centres: Vec<[f32; 3]> = (0..ks)
            .map(|_| std::array::from_fn(|_| rng.random_range(-3.0..3.0)))
            .collect();
        let spread: Vec<[f32; 3]> = (0..ks)
            .map(|_| std::array::from_fn(|_| rng.random_range(0.02..0.3)))
            .collect();
        for i in 0..n {
            let c = i % ks;
            let z = normal(rng, 3, 1.0);
            points.push(std::array::from_fn(|a| {
                centres[c][a] + spread[c][a] * z[a] + 10.0
            }));
            labels.push(c as u32);
        }
        offsets.push(points.len());
    }
    (points, offsets, labels)
}

fn flat(m: &Mixtures) -> (Vec<f32>, Vec<f64>) {
    let mut v: Vec<f64> = m.weights.clone();
    v.extend(m.means.iter().flatten());
    v.extend(m.covariances.iter().flatten().flatten());
    v.extend(&m.loglik);
    (v.iter().map(|&x| x as f32).collect(), v)
}

#[test]
fn em_kernels_match_the_f64_reference() {
    let mut devs = vec![("cpu", cpu())];
    devs.extend(fallback().map(|d| ("fallback", d)));
    for (name, dev) in devs {
        let (mut rng, seed) = rng(&format!("em {name}"));
        let (points, offsets, labels) = random_batch(&mut rng, 7, 4);
        let batch = EmBatch {
            points: &points,
            offsets: &offsets,
            labels: &labels,
            k: 5,
        };
        let p = EmParams::default();
        let got = fit(&dev, &batch, &p).unwrap();
        let want = fit_native::<f64>(&batch, &p);
        assert_eq!(got.empty, want.empty, "{name} (seed {seed}): empty flags");
        assert_eq!(
            got.iterations, want.iterations,
            "{name} (seed {seed}): iterations"
        );
        // Well-separated clusters seeded with their true labels: EM moves the responsibilities
        // little, so f32 stays within ~1e-5 of f64 over the iterations (sums of a few hundred
        // terms, a covariance's relative rounding ~1e-6); 1e-4 leaves margin.
        let (g, _) = flat(&got);
        let (_, w) = flat(&want);
        assert_close(&format!("em {name}"), seed, &g, &w, 1e-4);
        assert!(
            got.empty[2 * 5..3 * 5].iter().all(|&e| e),
            "a scene without points has no components"
        );
    }
}

#[test]
fn em_recovers_a_known_mixture() {
    let (mut rng, seed) = rng("em recovery");
    let means = [[0.0f32, 0.0, 0.0], [1.0, 0.5, 0.0], [0.0, 1.2, 0.8]];
    let sd = [[0.1f32, 0.2, 0.05], [0.15, 0.1, 0.1], [0.05, 0.05, 0.25]];
    let n = 6000;
    let (mut points, mut labels, mut truth) = (Vec::new(), Vec::new(), Vec::new());
    for i in 0..n {
        let c = if i < 3000 {
            0
        } else if i < 4800 {
            1
        } else {
            2
        };
        truth.push(c);
        let z = normal(&mut rng, 3, 1.0);
        points.push(std::array::from_fn(|a| means[c][a] + sd[c][a] * z[a]));
        // Seeds: the true component, except a fifth relabelled at random.
        labels.push(if rng.random_range(0..5) == 0 {
            rng.random_range(0..3)
        } else {
            c as u32
        });
    }
    let batch = EmBatch {
        points: &points,
        offsets: &[0, n],
        labels: &labels,
        k: 3,
    };
    let mut devs = vec![("cpu", cpu())];
    devs.extend(fallback().map(|d| ("fallback", d)));
    for (name, dev) in devs {
        let m = fit(&dev, &batch, &EmParams::default()).unwrap();
        assert!(
            m.converged[0],
            "{name}: not converged in {} iterations",
            m.iterations[0]
        );
        // EM is judged against the sample moments of the points each component actually drew,
        // not the generating parameters: those differ by sampling error (a variance by
        // sqrt(2/n) ~ 4% with 1200 points), which says nothing about EM and made a 10% bound
        // fail for some seeds. What separates EM from the sample moments is the far tails that
        // the neighbouring component claims, the 1e-3 stopping tolerance and the 1e-5 added to
        // each variance: bounds of 1e-4 on a weight and 0.1% on the moments failed for 9 of 60
        // seeds (by up to 0.2%), those used here (1e-3, 1% of an sd or a variance, 4x below the
        // sampling error) held for 200 of 200.
        for c in 0..3 {
            let own: Vec<[f64; 3]> = (0..n)
                .filter(|&i| truth[i] == c)
                .map(|i| points[i].map(f64::from))
                .collect();
            let count = own.len() as f64;
            let mean: [f64; 3] =
                std::array::from_fn(|a| own.iter().map(|p| p[a]).sum::<f64>() / count);
            assert!(
                (m.weights[c] - count / n as f64).abs() < 1e-3,
                "{name} (seed {seed}): weight {c} {} vs {}",
                m.weights[c],
                count / n as f64
            );
            for a in 0..3 {
                let var = own.iter().map(|p| (p[a] - mean[a]).powi(2)).sum::<f64>() / count;
                let sd = var.sqrt();
                assert!(
                    (m.means[c][a] - mean[a]).abs() < 1e-2 * sd,
                    "{name} (seed {seed}): mean {c} {:?} vs {mean:?}",
                    m.means[c]
                );
                let reg = EmParams::default().reg_covar;
                assert!(
                    (m.covariances[c][a][a] - var - reg).abs() < 1e-2 * var,
                    "{name} (seed {seed}): variance {c},{a} {} vs {var} + {reg}",
                    m.covariances[c][a][a]
                );
            }
        }
    }
}

#[test]
fn em_never_lowers_the_likelihood_without_regularisation() {
    // Overlapping clusters of 300-800 points seeded with random labels, so EM has work to do
    // and no component is left with the handful of points whose covariance would collapse
    // (a singular covariance turns the comparison into one of rounding errors).
    let (mut rng, seed) = rng("em monotone");
    let (mut points, mut offsets, mut labels) = (Vec::new(), vec![0], Vec::new());
    for _ in 0..24 {
        let ks = rng.random_range(1..=3u32);
        let centres: Vec<[f32; 3]> = (0..ks)
            .map(|_| std::array::from_fn(|_| rng.random_range(-0.3..0.3)))
            .collect();
        for _ in 0..rng.random_range(300..800) {
            let c = rng.random_range(0..ks) as usize;
            let z = normal(&mut rng, 3, 0.2);
            points.push(std::array::from_fn(|a| centres[c][a] + z[a]));
            labels.push(rng.random_range(0..ks));
        }
        offsets.push(points.len());
    }
    let batch = EmBatch {
        points: &points,
        offsets: &offsets,
        labels: &labels,
        k: 3,
    };
    let p = EmParams {
        reg_covar: 1e-12,
        tol: 1e-10,
        max_iter: 60,
    };
    let m = fit_native::<f64>(&batch, &p);
    let mut steps = 0;
    for (s, trace) in m.trace.iter().enumerate() {
        for (i, w) in trace.windows(2).enumerate() {
            assert!(
                w[1] >= w[0] - 1e-9,
                "seed {seed}, scene {s}: iteration {} lowers the mean log-likelihood {} -> {}",
                i + 2,
                w[0],
                w[1]
            );
            steps += 1;
        }
    }
    assert!(steps > 200, "only {steps} iterations checked");
}

#[test]
fn degenerate_clusters_stay_finite_and_empty_components_are_flagged() {
    // A flat lid (all points in one plane), a thin book, 3 points, and label 1 unused.
    let mut points = Vec::new();
    let mut labels = Vec::new();
    for i in 0..200 {
        let (u, v) = ((i % 20) as f32 * 0.01, (i / 20) as f32 * 0.01);
        points.push([u, 0.9, v]);
        labels.push(0);
    }
    for i in 0..100 {
        points.push([
            2.0 + (i % 10) as f32 * 0.02,
            0.9 + (i % 3) as f32 * 1e-4,
            1.0 + (i / 10) as f32 * 0.03,
        ]);
        labels.push(2);
    }
    for x in [[4.0, 1.0, 4.0], [4.01, 1.0, 4.0], [4.0, 1.01, 4.0]] {
        points.push(x);
        labels.push(3);
    }
    let batch = EmBatch {
        points: &points,
        offsets: &[0, points.len()],
        labels: &labels,
        k: 4,
    };
    let mut devs = vec![("cpu", cpu())];
    devs.extend(fallback().map(|d| ("fallback", d)));
    for (name, dev) in devs {
        let m = fit(&dev, &batch, &EmParams::default()).unwrap();
        let (v, _) = flat(&m);
        assert!(
            v.iter().all(|x| x.is_finite()),
            "{name}: non-finite parameters"
        );
        assert_eq!(m.empty, vec![false, true, false, false], "{name}");
        assert_eq!(m.weights[1], 0.0);
        let reg = EmParams::default().reg_covar;
        assert!((m.covariances[1][0][0] - reg).abs() < 1e-9 && m.covariances[1][0][1] == 0.0);
        // The lid's normal direction keeps exactly reg_covar of variance.
        assert!(
            (m.covariances[0][1][1] - reg).abs() < 1e-7,
            "{name}: {}",
            m.covariances[0][1][1]
        );
        assert!(m.loglik[0].is_finite());
    }
}

#[test]
fn scene_offsets_fold_sorted_ids_and_name_the_first_out_of_order() {
    assert_eq!(scene_offsets(&[]).unwrap(), vec![0]);
    // Scene 1 has no points; scene 3 is the last.
    assert_eq!(
        scene_offsets(&[0, 0, 2, 3, 3, 3]).unwrap(),
        vec![0, 2, 2, 3, 6]
    );
    assert_eq!(
        scene_offsets(&[0, 2, 1]).unwrap_err(),
        "not sorted: entry 2 is 1 after 2"
    );
    // A huge id would allocate offsets for every scene below it.
    assert!(scene_offsets(&[0, u32::MAX])
        .unwrap_err()
        .contains("at most"));
}

/// A scene of many chunks (2048 points each) runs them side by side; its sums split at the
/// same points on one thread as on several, so the fit is the same to the bit. Its
/// responsibilities, written chunk by chunk, are the f64 reference's point by point.
#[test]
fn a_large_scene_fits_to_the_same_bits_on_any_thread_count() {
    let (mut rng, seed) = rng("em threads");
    // Three overlapping clusters 10 cm apart, 5 cm wide, around (1, 2, 0.5); 15 chunks, the
    // last one short; a fourth component that no point is labelled with (it empties).
    let n = 30_001;
    let points: Vec<[f32; 3]> = (0..n)
        .map(|i| {
            let z = normal(&mut rng, 3, 0.05);
            let centre = [1.0, 2.0, 0.5];
            std::array::from_fn(|a| centre[a] + z[a] + if i % 3 == a { 0.1 } else { 0.0 })
        })
        .collect();
    let labels: Vec<u32> = (0..n as u32).map(|i| [0, 1, 3][i as usize % 3]).collect();
    let batch = EmBatch {
        points: &points,
        offsets: &[0, n],
        labels: &labels,
        k: 5,
    };
    let p = EmParams::default();
    let fit_on = |threads| {
        let pool = rayon::ThreadPoolBuilder::new()
            .num_threads(threads)
            .build()
            .unwrap();
        pool.install(|| fit(&cpu(), &batch, &p).unwrap())
    };
    let one = fit_on(1);
    assert!(one.iterations[0] > 1, "seed {seed}: EM had nothing to do");
    assert_eq!(one.empty, [false, false, true, false, true], "seed {seed}");
    for threads in [2, 3] {
        assert_eq!(
            one,
            fit_on(threads),
            "seed {seed}: 1 thread against {threads}"
        );
    }
    let want = fit_native::<f64>(&batch, &p);
    assert_eq!(one.resp.len(), n * 5);
    for (i, (g, w)) in one.resp.chunks(5).zip(want.resp.chunks(5)).enumerate() {
        let sum: f32 = g.iter().sum();
        assert!(
            (sum - 1.0).abs() < 1e-5,
            "seed {seed}: point {i} sums to {sum}"
        );
        assert!(
            g[2] == 0.0 && g[4] == 0.0,
            "seed {seed}: point {i} {g:?} in an empty component"
        );
        // Responsibilities in [0, 1] from f32 log-densities of a few nats (relative rounding
        // ~1e-7 each) after the same iterations: 7e-7 apart at most when measured; 1e-5
        // leaves margin and still catches any point or component out of place.
        for (a, b) in g.iter().zip(w) {
            assert!(
                (a - b).abs() < 1e-5,
                "seed {seed}: point {i} {g:?} against {w:?}"
            );
        }
    }
}
