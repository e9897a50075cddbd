"""Plan a recorded scene: the moves and openness actions that restore its goal state.

    python examples/plan_recording.py RECORDING WEIGHTS [--sample-steps S] [--chains C]

RECORDING holds `walkthrough/` and `unshuffle/` (each `depth.npy`, `rgb.npy`, `poses.npy`, as
`unshuffle gen --frames` writes them), `intrinsics.json` and optionally `openables.json`.
Prints plan.json.
"""

import argparse
import json
from pathlib import Path

import numpy as np

import unshuffle


def load_stage(folder):
    return {k: np.load(Path(folder) / f"{k}.npy") for k in ["depth", "rgb", "poses"]}


def main():
    p = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    p.add_argument("recording", type=Path)
    p.add_argument("weights")
    p.add_argument("--sample-steps", type=int, default=200)
    p.add_argument("--chains", type=int, default=16)
    a = p.parse_args()
    openables = a.recording / "openables.json"
    plan = unshuffle.plan(
        load_stage(a.recording / "walkthrough"),
        load_stage(a.recording / "unshuffle"),
        json.loads((a.recording / "intrinsics.json").read_text()),
        a.weights,
        openables=json.loads(openables.read_text()) if openables.exists() else None,
        sample_steps=a.sample_steps,
        chains=a.chains,
    )
    print(json.dumps(plan, indent=2))


if __name__ == "__main__":
    main()
