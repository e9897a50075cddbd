#!/usr/bin/env python3
"""Tunes the geometry + colour matcher's cost (`eval --geometry-cost`) by coordinate descent.

    python3 benches/tune_geometry.py BIN OUT.json NAME=EPISODES:TOKENS [NAME=EPISODES:TOKENS ...]

Each NAME=EPISODES:TOKENS is one condition of the mixture: its episodes and the token set
`perceive` made of them (`perceive --condition C --episodes EPISODES --out TOKENS`). A point's
score is its Success averaged over the conditions (Fixed Strict breaks ties). From `START`
(the default before this tuning, 10,1,1,6), each weight in turn takes every value of its list with the others
held (one `eval` a condition scores them all), and keeps the best; the passes repeat until one
changes nothing (at most three). OUT.json gets every point scored, by condition, and the best.
Only the standard library: it drives the release binary.
"""
import json
import os
import subprocess
import sys

# The weights in `--geometry-cost`'s order and the values each tries.
GRID = {
    "rgb": [2, 5, 7.5, 10, 15, 20, 30],
    "shape": [0, 0.25, 0.5, 1, 2, 4],
    "count": [0, 0.25, 0.5, 1, 2, 4],
    "stay": [2, 3, 4, 5, 6, 8, 10, 14],
    "distance": [0, 0.1, 0.25, 0.5, 1, 2],
    "height": [0, 0.25, 0.5, 1, 2, 4],
    "weight": [0, 0.1, 0.25, 0.5, 1, 2],
}
START = {"rgb": 10, "shape": 1, "count": 1, "stay": 6, "distance": 0, "height": 0, "weight": 0}


def text(point):
    return ",".join(f"{point[k]:g}" for k in GRID)


def score(binary, conditions, points):
    """{text(point): {condition: (success, fixed strict)}} for every point, one eval a condition."""
    out = {text(p): {} for p in points}
    costs = [a for p in points for a in ("--geometry-cost", text(p))]
    # eval names a row by its cost only when it sweeps two or more.
    if len(points) == 1:
        costs += ["--geometry-cost", "0,0,0,0"]
    for name, (episodes, tokens) in conditions.items():
        args = [binary, "--backend", "cpu", "eval", "--episodes", episodes, "--tokens", tokens,
                "--method", "km-geometry", "--json", *costs]
        run = subprocess.run(args, capture_output=True, text=True)
        if run.returncode != 0:
            sys.exit(f"{' '.join(args)} failed:\n{run.stderr}")
        for row in json.loads(run.stdout):
            cost = row["method"].split("(cost ")[-1].rstrip(")")
            # The printed cost drops trailing zero terms; match by parsed value.
            key = canonical(cost)
            if key in out:
                s = row["summary"]
                out[key][name] = (100 * s["success"]["mean"], 100 * s["fixed_strict"]["mean"])
    return out


def canonical(cost):
    w = [float(x) for x in cost.split(",")]
    w += [0.0] * (len(GRID) - len(w))
    return text(dict(zip(GRID, w)))


def mean(by_condition):
    if not by_condition:
        sys.exit("a point's rows were not found in eval's output")
    s = [v[0] for v in by_condition.values()]
    f = [v[1] for v in by_condition.values()]
    return (sum(s) / len(s), sum(f) / len(f))


def main():
    if len(sys.argv) < 4:
        sys.exit(__doc__)
    binary, out_path = sys.argv[1], sys.argv[2]
    conditions = {}
    for spec in sys.argv[3:]:
        name, _, dirs = spec.partition("=")
        episodes, _, tokens = dirs.partition(":")
        if not (name and episodes and tokens):
            sys.exit(f"{spec!r}: expected NAME=EPISODES:TOKENS")
        conditions[name] = (episodes, tokens)
    scored = {}
    best = dict(START)
    for sweep in range(3):
        changed = False
        for key, values in GRID.items():
            points = [dict(best, **{key: v}) for v in values]
            todo = [p for p in points if text(p) not in scored]
            if todo:
                scored.update(score(binary, conditions, todo))
            top = max(points, key=lambda p: mean(scored[text(p)]))
            s, f = mean(scored[text(top)])
            print(f"pass {sweep + 1}, {key}: {top[key]:g} ({text(top)}: Success {s:.2f}, Fixed Strict {f:.2f})",
                  flush=True)
            if top[key] != best[key]:
                best, changed = top, True
        if not changed:
            break
    rows = [{"cost": k, "mean": mean(v), "by_condition": v} for k, v in scored.items()]
    rows.sort(key=lambda r: r["mean"], reverse=True)
    result = {
        "conditions": {k: {"episodes": e, "tokens": t} for k, (e, t) in conditions.items()},
        "start": text(START),
        "start_score": {"mean": mean(scored[text(START)]), "by_condition": scored[text(START)]},
        "best": text(best),
        "best_score": {"mean": mean(scored[text(best)]), "by_condition": scored[text(best)]},
        "points": rows,
    }
    with open(out_path + ".tmp", "w") as f:
        json.dump(result, f, indent=1)
    os.replace(out_path + ".tmp", out_path)
    print(f"best {text(best)}: {mean(scored[text(best)])} against the start's {mean(scored[text(START)])}")


if __name__ == "__main__":
    main()
