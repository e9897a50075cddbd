"""The recordings of README's "Bounded work on any input" table, from one `gen --frames`
episode, and `plan` on each with its wall time and peak memory (GNU time).

    unshuffle gen --split test --episodes 1 --frames --out /tmp/rec
    python benches/bad_recordings.py /tmp/rec/test_000_00 /tmp/cases target/release/unshuffle

Needs numpy. The long recordings repeat each frame in place (2048 frames: about 1.4 GB).
"""
import json
import os
import subprocess
import sys

import numpy as np


def make(src, dst, reps=1, poses=None, depth=None):
    for s in ["walkthrough", "unshuffle"]:
        os.makedirs(f"{dst}/{s}", exist_ok=True)
        for f in ["depth", "rgb", "poses"]:
            a = np.repeat(np.load(f"{src}/{s}/{f}.npy"), reps, axis=0)
            if f == "poses" and poses:
                a = poses(s, a)
            if f == "depth" and depth:
                a = depth(s, a)
            np.save(f"{dst}/{s}/{f}.npy", a)
    e = json.load(open(f"{src}/episode.json"))
    json.dump(e["intrinsics"], open(f"{dst}/intrinsics.json", "w"))
    json.dump(e["room"]["openables"], open(f"{dst}/openables.json", "w"))


def identical(stages):
    def edit(s, a):
        if s in stages:
            a[:] = a[0]
        return a
    return edit


def noisy(seed=0):
    """Each camera turned N(0, 3 degrees) about the vertical and moved N(0, 5 cm) an axis."""
    rng = np.random.default_rng(seed)

    def edit(s, a):
        for m in a:
            th = np.radians(rng.normal(0, 3.0))
            c, sn = np.cos(th), np.sin(th)
            r = np.array([[c, 0, sn], [0, 1, 0], [-sn, 0, c]], np.float32)
            m[:3, :3] = r @ m[:3, :3]
            m[:3, 3] += rng.normal(0, 0.05, 3).astype(np.float32)
        return a
    return edit


def main(src, out, binary):
    both = ["walkthrough", "unshuffle"]
    cases = [
        ("as recorded", {}, []),
        ("all poses identical", {"poses": identical(both)}, []),
        ("all poses identical, registered", {"poses": identical(both)}, ["--register"]),
        ("all poses identical, 256 frames", {"reps": 4, "poses": identical(both)}, []),
        ("unshuffle depth in whole metres",
         {"depth": lambda s, a: np.round(a) if s == "unshuffle" else a}, []),
        ("unshuffle poses identical", {"poses": identical(["unshuffle"])}, []),
        ("pose noise 3 degrees / 5 cm", {"poses": noisy()}, []),
        ("2048 frames", {"reps": 32}, []),
        ("1024 frames, registered", {"reps": 16}, ["--register"]),
    ]
    weights = os.path.join(os.path.dirname(__file__), "..", "data", "pointer.safetensors")
    for name, edits, args in cases:
        d = os.path.join(out, name.replace(" ", "_").replace(",", "").replace("/", ""))
        make(src, d, **edits)
        cmd = ["/usr/bin/time", "-f", "%e s wall, %M KB", binary, "--backend", "cpu", "plan",
               "--walkthrough", f"{d}/walkthrough", "--unshuffle", f"{d}/unshuffle",
               "--intrinsics", f"{d}/intrinsics.json", "--openables", f"{d}/openables.json",
               "--weights", weights, "--out", f"{d}/plan.json", *args]
        r = subprocess.run(cmd, capture_output=True, text=True)
        warnings = sum(line.startswith("warning") for line in r.stderr.splitlines())
        print(f"{name}: {r.stderr.strip().splitlines()[-1]}, {warnings} warnings")


if __name__ == "__main__":
    main(*sys.argv[1:4])
