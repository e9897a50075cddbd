"""The whole sampling loop against a PyTorch loop doing the same steps, in one run.

    python benches/sample_against_pytorch.py --unshuffle target/release/unshuffle \
        --weights data/regress.safetensors --tokens data/tokens --chains 51 --steps 50

`unshuffle sample` (token assembly, forward, Brownian-bridge reverse step of SPEC section 7
with Philox noise, aggregation over chains, files) is timed by its own report ("in X s",
reading weights and tokens excluded); the PyTorch side runs, on the same token set and the same
chains and steps, the SPEC denoiser of ../shared/bench/pytorch_chains.py (random weights of the
weights' config: only the time matters) in eager mode: per step it writes the state into the
query tokens' first 10 slots, runs the forward pass with the padding mask, takes x0_hat =
x_t - eps (objective `grad`), the reverse step's mean and torch.randn noise; then the mean and
spread over chains, saved with numpy. Threads: whatever both default to on this machine.
"""
import argparse, json, os, re, subprocess, sys, tempfile, time

import numpy as np
import torch

HERE = os.path.dirname(os.path.abspath(__file__))
sys.path.insert(0, os.path.join(HERE, "..", "..", "shared", "bench"))
from pytorch_chains import CONFIGS, Denoiser  # noqa: E402

T = 1000


def schedule(steps):
    """SPEC section 7: the linear m_t, var_t and the step list, in f64."""
    m = np.linspace(0.001, 0.999, T)
    var = 2.0 * (m - m * m)
    lst = [int(np.float32((T - 1) - i * ((T - 1) / (steps - 2)))) for i in range(steps - 2)]
    return m.tolist(), var.tolist(), lst + [1, 0]


def pytorch_loop(a, config):
    d, layers, heads = CONFIGS[config]
    model = Denoiser(d, layers, heads).eval()
    q0 = torch.from_numpy(np.load(os.path.join(a.tokens, "query.npy")))
    c0 = torch.from_numpy(np.load(os.path.join(a.tokens, "context.npy")))
    qm = torch.from_numpy(np.load(os.path.join(a.tokens, "query_mask.npy")).astype(bool))
    cm = torch.from_numpy(np.load(os.path.join(a.tokens, "context_mask.npy")).astype(bool))
    e, nq, _ = q0.shape
    rep = lambda x: x.repeat_interleave(a.chains, 0)
    query, context = rep(q0), rep(c0)
    pad = ~torch.cat([rep(qm), rep(cm)], 1)
    m, var, steps = schedule(a.steps)
    x_t_end = query[..., :10].clone()
    with torch.inference_mode():
        t0 = time.perf_counter()
        x = x_t_end.clone()
        for i, t in enumerate(steps):
            q = query.clone()
            q[..., :10] = x
            eps = model(q, context, pad, torch.full((query.shape[0],), t))
            x0_hat = x - eps
            if t == 0:
                x = x0_hat
                break
            n = steps[i + 1]
            s2 = max((var[t] - var[n] * (1 - m[t]) ** 2 / (1 - m[n]) ** 2) * var[n] / var[t], 0.0)
            mean = ((1 - m[n]) * x0_hat + m[n] * x_t_end
                    + ((var[n] - s2) / var[t]) ** 0.5 * (x - (1 - m[t]) * x0_hat - m[t] * x_t_end))
            x = mean + s2 ** 0.5 * torch.randn_like(mean)
        x = x.reshape(e, a.chains, nq, 10)
        mean = x.mean(1)
        spread = ((x - mean[:, None]) ** 2).sum(-1).mean(1).sqrt()
        with tempfile.TemporaryDirectory() as out:
            np.save(os.path.join(out, "x0.npy"), x.numpy())
            np.save(os.path.join(out, "x0_mean.npy"), mean.numpy())
            np.save(os.path.join(out, "spread.npy"), spread.numpy())
        dt = time.perf_counter() - t0
    return e * a.chains * a.steps / dt, dt


def main():
    ap = argparse.ArgumentParser()
    ap.add_argument("--unshuffle", default="target/release/unshuffle")
    ap.add_argument("--backend", default="cpu")
    ap.add_argument("--weights", default="data/regress.safetensors")
    ap.add_argument("--config", default="small", choices=CONFIGS, help="the weights' config")
    ap.add_argument("--tokens", default="data/tokens")
    ap.add_argument("--chains", type=int, default=51)
    ap.add_argument("--steps", type=int, default=50)
    ap.add_argument("--json", action="store_true")
    a = ap.parse_args()
    with tempfile.TemporaryDirectory() as out:
        cmd = [a.unshuffle, "--backend", a.backend, "sample", "--weights", a.weights, "--batch",
               a.tokens, "--chains", str(a.chains), "--sample-steps", str(a.steps), "--out", out]
        run = subprocess.run(cmd, capture_output=True, text=True)
        if run.returncode != 0:
            sys.exit(f"unshuffle sample failed: {run.stderr.strip()}")
        found = re.search(r"in ([0-9.]+) s", run.stdout + run.stderr)
        if not found:
            sys.exit(f"no time in unshuffle's report: {run.stdout.strip()}")
    dt_u = float(found.group(1))
    e = np.load(os.path.join(a.tokens, "query.npy")).shape[0]
    rate_u = e * a.chains * a.steps / dt_u
    rate_t, dt_t = pytorch_loop(a, a.config)
    result = {"config": a.config, "episodes": e, "chains": a.chains, "steps": a.steps,
              "unshuffle_s": dt_u, "unshuffle_chain_steps_per_s": rate_u, "pytorch_s": dt_t,
              "pytorch_chain_steps_per_s": rate_t, "ratio": rate_u / rate_t,
              "torch": torch.__version__, "threads": torch.get_num_threads()}
    if a.json:
        print(json.dumps(result))
    else:
        print(f"{a.config}, {e} episodes x {a.chains} chains x {a.steps} steps")
        print(f"unshuffle sample ({a.backend}): {dt_u:.2f} s, {rate_u:.0f} chain-steps/s")
        print(f"PyTorch {torch.__version__} loop ({torch.get_num_threads()} threads): "
              f"{dt_t:.2f} s, {rate_t:.0f} chain-steps/s")
        print(f"ratio: {rate_u / rate_t:.2f}x")


if __name__ == "__main__":
    main()
