"""Batched EM (`unshuffle fit-gmm`) against scikit-learn's GaussianMixture fitted scene by scene,
on the same scenes with the same settings, in one run (the speed issue's comparison).

    pip install numpy scikit-learn threadpoolctl      # once, in a virtual environment
    python benches/em_against_sklearn.py --unshuffle target/release/unshuffle [--scenes 256]

The scenes: 1-5 components each (uniform), 4-1500 points a component (one component in twenty
has 4), anisotropic Gaussians 1-5 cm wide (one in five nearly planar: 1 mm thick), their
centres spread over a 4 m x 3 m x 2 m room. Both fits start from the generating labels (one-hot
responsibilities, then an M-step), full covariances, reg_covar 1e-6, tol 1e-3, max_iter 100;
scikit-learn runs on one thread, fit-gmm on its backend's threads. Reported: both times (fit-gmm's
own fit time and its whole command), the ratio, and the largest difference of the final mean
log-likelihood per point between the two (nats), which must stay under 0.01."""
import argparse, json, os, subprocess, sys, tempfile, time

os.environ.setdefault("OMP_NUM_THREADS", "1")
import numpy as np
from threadpoolctl import threadpool_limits
from sklearn.mixture import GaussianMixture

REG, TOL, MAX_ITER = 1e-6, 1e-3, 100


def make_scenes(n_scenes, seed):
    rng = np.random.default_rng(seed)
    points, scene, labels = [], [], []
    for s in range(n_scenes):
        k = int(rng.integers(1, 6))
        for c in range(k):
            n = 4 if rng.random() < 0.05 else int(rng.integers(5, 1501))
            widths = rng.uniform(0.01, 0.05, 3)
            if rng.random() < 0.2:
                widths[2] = 0.001
            q, _ = np.linalg.qr(rng.normal(size=(3, 3)))
            centre = rng.uniform([0, 0, 0], [4, 3, 2])
            x = centre + (rng.normal(size=(n, 3)) * widths) @ q.T
            points.append(x)
            scene.append(np.full(n, s, np.uint32))
            labels.append(np.full(n, c, np.uint32))
    return (np.concatenate(points).astype(np.float32), np.concatenate(scene),
            np.concatenate(labels))


def sklearn_fit(x, lab):
    """One scene: the M-step of the one-hot labels as the initialisation, then sklearn's EM."""
    x = x.astype(np.float64)
    k = int(lab.max()) + 1
    resp = np.eye(k)[lab]
    nk = resp.sum(0) + 10 * np.finfo(np.float64).eps
    means = resp.T @ x / nk[:, None]
    covs = np.empty((k, 3, 3))
    for j in range(k):
        d = x - means[j]
        covs[j] = (resp[:, j, None] * d).T @ d / nk[j] + REG * np.eye(3)
    gm = GaussianMixture(k, covariance_type="full", reg_covar=REG, tol=TOL, max_iter=MAX_ITER,
                         weights_init=nk / nk.sum(), means_init=means,
                         precisions_init=np.linalg.inv(covs))
    gm.fit(x)
    return gm.lower_bound_, gm.n_iter_


def main():
    ap = argparse.ArgumentParser()
    ap.add_argument("--unshuffle", default="target/release/unshuffle")
    ap.add_argument("--backend", default="cpu")
    ap.add_argument("--scenes", type=int, default=256)
    ap.add_argument("--seed", type=int, default=1)
    ap.add_argument("--json", action="store_true")
    a = ap.parse_args()
    points, scene, labels = make_scenes(a.scenes, a.seed)
    with tempfile.TemporaryDirectory() as tmp:
        np.save(os.path.join(tmp, "points.npy"), points)
        np.save(os.path.join(tmp, "scene.npy"), scene)
        np.save(os.path.join(tmp, "labels.npy"), labels)
        out = os.path.join(tmp, "out")
        cmd = [a.unshuffle, "--backend", a.backend, "fit-gmm", "--input", tmp, "--out", out,
               "--reg-covar", str(REG), "--tol", str(TOL), "--max-iter", str(MAX_ITER)]
        t0 = time.perf_counter()
        run = subprocess.run(cmd, capture_output=True, text=True)
        ours_wall = time.perf_counter() - t0
        if run.returncode != 0:
            sys.exit(f"fit-gmm failed: {run.stderr.strip()}")
        # fit-gmm's own fit time: "... in 0.123 s; wrote ..."
        ours_fit = float(run.stderr.split(" in ")[-1].split(" s;")[0])
        ours_ll = np.load(os.path.join(out, "loglik.npy")).astype(np.float64)
        ours_it = np.load(os.path.join(out, "iterations.npy"))
    offsets = np.searchsorted(scene, np.arange(a.scenes + 1))
    ref_ll, ref_it = np.empty(a.scenes), np.empty(a.scenes, int)
    with threadpool_limits(1):
        t0 = time.perf_counter()
        for s in range(a.scenes):
            sl = slice(offsets[s], offsets[s + 1])
            ref_ll[s], ref_it[s] = sklearn_fit(points[sl], labels[sl])
        ref_time = time.perf_counter() - t0
    diff = np.abs(ours_ll - ref_ll)
    result = {
        "scenes": a.scenes, "points": int(len(points)),
        "sklearn_s": ref_time, "fit_gmm_fit_s": ours_fit, "fit_gmm_command_s": ours_wall,
        "ratio_fit": ref_time / ours_fit, "ratio_command": ref_time / ours_wall,
        "max_loglik_diff_nats": float(diff.max()), "mean_loglik_diff_nats": float(diff.mean()),
        "iterations_sklearn": int(ref_it.sum()), "iterations_fit_gmm": int(ours_it.sum()),
        "scenes_iterations_differ": int((ref_it != ours_it).sum()),
    }
    if a.json:
        print(json.dumps(result))
    else:
        print(f"{a.scenes} scenes, {len(points)} points")
        print(f"scikit-learn, scene by scene, 1 thread: {ref_time:.3f} s ({ref_it.sum()} iterations)")
        print(f"fit-gmm ({a.backend}): fit {ours_fit:.3f} s, whole command {ours_wall:.3f} s "
              f"({ours_it.sum()} iterations)")
        print(f"ratio: {ref_time / ours_fit:.1f}x (fit), {ref_time / ours_wall:.1f}x (command)")
        print(f"final mean log-likelihood per point: largest difference {diff.max():.2e} nats, "
              f"mean {diff.mean():.2e}; {(ref_it != ours_it).sum()} scenes differ in iterations")
    if diff.max() > 0.01:
        sys.exit("the log-likelihoods differ by more than 0.01 nats a point")


if __name__ == "__main__":
    main()
