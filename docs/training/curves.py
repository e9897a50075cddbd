"""Draws a run's validation loss and validation Success against the step (one PNG).

    python docs/training/curves.py RUN_DIR NAME OUT.png

RUN_DIR holds NAME.loss.jsonl (written by `unshuffle train`) and eval_STEP.json (written by
`docs/training/curves.sh`: `unshuffle eval --json` of the weights after STEP steps). Needs
matplotlib. Also prints the Success points as a Markdown table row.
"""

import glob
import json
import os
import re
import sys

import matplotlib

matplotlib.use("Agg")
import matplotlib.pyplot as plt  # noqa: E402


def main(run_dir: str, name: str, out: str) -> None:
    train, val = [], []
    with open(os.path.join(run_dir, f"{name}.loss.jsonl")) as f:
        for line in f:
            row = json.loads(line)
            train.append((row["step"], row["loss"]))
            if row.get("val_loss") is not None:
                val.append((row["step"], row["val_loss"]))
    success = {}
    for path in glob.glob(os.path.join(run_dir, "eval_*.json")):
        step = int(re.search(r"eval_(\d+)\.json$", path).group(1))
        with open(path) as f:
            for row in json.load(f):
                s = row["summary"]["success"]
                success.setdefault(row["method"], []).append(
                    (step, 100 * s["mean"], 100 * s["lo"], 100 * s["hi"])
                )
    fig, (ax_loss, ax_success) = plt.subplots(1, 2, figsize=(11, 4))
    ax_loss.plot(*zip(*train), lw=0.5, color="tab:blue", alpha=0.5, label="training")
    ax_loss.plot(*zip(*val), lw=1.5, color="tab:red", label="validation")
    ax_loss.set_yscale("log")
    ax_loss.set_xlabel("step")
    ax_loss.set_ylabel("loss")
    ax_loss.legend()
    for method, points in sorted(success.items()):
        points.sort()
        steps = [p[0] for p in points]
        ax_success.plot(steps, [p[1] for p in points], marker="o", label=method)
        ax_success.fill_between(steps, [p[2] for p in points], [p[3] for p in points], alpha=0.2)
        print(f"| {name}: {method} | " + " | ".join(f"{p[1]:.1f}" for p in points) + " |")
    ax_success.set_xlabel("step")
    ax_success.set_ylabel("validation Success % (8 chains x 20 steps)")
    ax_success.legend()
    fig.suptitle(f"{name}: validation loss and Success")
    fig.tight_layout()
    fig.savefig(out, dpi=100)


if __name__ == "__main__":
    main(*sys.argv[1:4])
