"""The Python package against the command line: plans from arrays equal `unshuffle plan`'s,
sharded perception merges into the whole run's token set (also as Ray tasks), engine errors
arrive as `unshuffle.UnshuffleError`, and the AI2-THOR helpers give hand-worked values.

The command line binary is `$UNSHUFFLE_BIN`, else the repository's `target/release/unshuffle`
(`cargo build --release`)."""

import json
import math
import os
import shutil
import subprocess
import sys
from pathlib import Path

import numpy as np
import pytest

import unshuffle

ROOT = Path(__file__).resolve().parents[2]
DATA = ROOT / "data"
WEIGHTS = str(DATA / "pointer.safetensors")
FAST = ["--sample-steps", "20", "--chains", "4"]


def cli(*args):
    binary = os.environ.get("UNSHUFFLE_BIN", str(ROOT / "target" / "release" / "unshuffle"))
    assert Path(binary).exists(), f"{binary} missing: run `cargo build --release` first"
    out = subprocess.run(
        [binary, "--backend", "cpu", *map(str, args)], capture_output=True, text=True
    )
    assert out.returncode == 0, out.stderr
    return out


@pytest.fixture(scope="module")
def recording(tmp_path_factory):
    """A generated test episode with frames (`gen --frames`) and an openness change, split
    into what a recording holds: two stage folders without ids, intrinsics, openables."""
    tmp = tmp_path_factory.mktemp("recording")
    cli("gen", "--split", "test", "--episodes", "4", "--frames", "--out", tmp / "gen")
    episodes = sorted(p for p in (tmp / "gen").iterdir() if p.is_dir())
    ep = next(e for e in episodes if json.loads((e / "episode.json").read_text())["opened"])
    meta = json.loads((ep / "episode.json").read_text())
    rec = tmp / "rec"
    for stage in ["walkthrough", "unshuffle"]:
        (rec / stage).mkdir(parents=True)
        for name in ["depth.npy", "rgb.npy", "poses.npy"]:
            shutil.copy(ep / stage / name, rec / stage / name)
    (rec / "intrinsics.json").write_text(json.dumps(meta["intrinsics"]))
    (rec / "openables.json").write_text(json.dumps(meta["room"]["openables"]))
    # The episode alone, with its frames and episode.json, for `eval`.
    (tmp / "one").mkdir()
    (tmp / "one" / ep.name).symlink_to(ep)
    return rec


def stage_arrays(folder):
    return {k: np.load(folder / f"{k}.npy") for k in ["depth", "rgb", "poses"]}


def test_plan_on_arrays_equals_the_cli_plan(recording, tmp_path):
    out = tmp_path / "plan.json"
    cli(
        "plan", "--walkthrough", recording / "walkthrough", "--unshuffle", recording / "unshuffle",
        "--intrinsics", recording / "intrinsics.json", "--openables", recording / "openables.json",
        "--weights", WEIGHTS, "--out", out, *FAST,
    )
    expected = json.loads(out.read_text())
    # The moves and openness actions of `eval --dump` on the same episode (frames from disk).
    dump = tmp_path / "dump"
    cli(
        "eval", "--episodes", recording.parent / "one", "--weights", WEIGHTS,
        "--method", "diffusion", "--dump", dump, *FAST,
    )
    (dumped,) = (dump / "diffusion_pointer").iterdir()
    dumped = json.loads(dumped.read_text())
    keep = lambda moves, keys: [{k: m[k] for k in keys} for m in moves]
    assert keep(expected["moves"], ["from", "to", "confidence"]) == keep(
        dumped["moves"], ["from", "to", "confidence"]
    )
    assert keep(expected["openness"], ["at", "openness"]) == keep(
        dumped["openness"], ["at", "openness"]
    )
    walkthrough = stage_arrays(recording / "walkthrough")
    shuffled = stage_arrays(recording / "unshuffle")
    # float64 poses (numpy's default) are taken as they are.
    shuffled["poses"] = shuffled["poses"].astype(np.float64)
    # numpy scalars in the intrinsics, as a user computing them would have.
    k = {
        key: (np.int64(v) if isinstance(v, int) else np.float64(v))
        for key, v in json.loads((recording / "intrinsics.json").read_text()).items()
    }
    plan = unshuffle.plan(
        walkthrough,
        shuffled,
        k,
        WEIGHTS,
        openables=json.loads((recording / "openables.json").read_text()),
        sample_steps=20,
        chains=4,
        backend="cpu",
    )
    assert plan == expected
    assert plan["version"] == 1 and plan["moves"] and plan["openness"]
    # Folders and files work as arrays and dicts do.
    again = unshuffle.plan(
        str(recording / "walkthrough"), recording / "unshuffle", str(recording / "intrinsics.json"),
        WEIGHTS, openables=str(recording / "openables.json"), sample_steps=20, chains=4,
        backend="cpu",
    )
    assert again == expected


def test_the_plan_example_plans_a_recording(recording, tmp_path):
    example = Path(__file__).resolve().parents[1] / "examples" / "plan_recording.py"
    out = subprocess.run(
        [sys.executable, str(example), str(recording), WEIGHTS, *FAST],
        capture_output=True, text=True, env={**os.environ, "UNSHUFFLE_BACKEND": "cpu"},
    )
    assert out.returncode == 0, out.stderr
    plan = json.loads(out.stdout)
    expected = tmp_path / "plan.json"
    cli(
        "plan", "--walkthrough", recording / "walkthrough", "--unshuffle", recording / "unshuffle",
        "--intrinsics", recording / "intrinsics.json", "--openables", recording / "openables.json",
        "--weights", WEIGHTS, "--out", expected, *FAST,
    )
    assert plan == json.loads(expected.read_text())


def test_bad_observations_raise_the_engines_errors(recording):
    w = stage_arrays(recording / "walkthrough")
    u = stage_arrays(recording / "unshuffle")
    k = json.loads((recording / "intrinsics.json").read_text())

    def error_of(walkthrough=w, intrinsics=k, openables=[]):
        with pytest.raises(unshuffle.UnshuffleError) as e:
            unshuffle.plan(walkthrough, u, intrinsics, WEIGHTS, openables=openables, backend="cpu")
        return str(e.value)

    with pytest.warns(UserWarning, match="no openables"):
        with pytest.raises(unshuffle.UnshuffleError):
            unshuffle.plan(w, u, {**k, "width": 200}, WEIGHTS, backend="cpu")
    millimetres = (w["depth"] * 1000).astype(np.uint16)
    assert "dtype uint16, expected a float array" in error_of({**w, "depth": millimetres})
    assert "beyond 100 m" in error_of({**w, "depth": w["depth"] * 1000})
    assert "fields of view" in error_of(intrinsics={**k, "fx": 1e300})
    openables = json.loads((recording / "openables.json").read_text())
    openables[0]["parts"] = []
    assert "openables[0]: no parts" in error_of(openables=openables)

    assert "uint8" in error_of({**w, "rgb": w["rgb"].astype(np.float32)})
    msg = error_of({**w, "poses": w["poses"][:-1]})
    assert 'walkthrough["poses"]' in msg and "expected" in msg
    assert "not a rotation" in error_of({**w, "poses": w["poses"] * 2})
    assert "intrinsics are 200 x 224" in error_of(intrinsics={**k, "width": 200})
    assert "fx" in error_of(intrinsics={**k, "fx": -1.0})
    assert "missing field" in error_of(intrinsics={"width": 224})
    assert "rgb" in error_of({"depth": w["depth"], "poses": w["poses"]})
    with pytest.raises(unshuffle.UnshuffleError, match="nothing.safetensors"):
        unshuffle.plan(w, u, k, "nothing.safetensors", openables=[], backend="cpu")


def test_thor_helpers_follow_ai2thor_conventions():
    k = unshuffle.thor_intrinsics(224, 224, 90.0)
    assert math.isclose(k["fx"], 112.0) and math.isclose(k["fy"], 112.0)
    assert (k["cx"], k["cy"]) == (112.0, 112.0)
    # fieldOfView is vertical: 300 x 200 at 60 degrees has f = 100 / tan 30.
    k = unshuffle.thor_intrinsics(300, 200, 60.0)
    assert math.isclose(k["fy"], 100 / math.tan(math.radians(30))) and k["fx"] == k["fy"]
    m = unshuffle.thor_pose((1.0, 1.5, -2.0), 0.0, 0.0)
    assert m.shape == (4, 4) and m.dtype == np.float32
    np.testing.assert_allclose(m[:3, :3], np.eye(3), atol=1e-6)
    np.testing.assert_allclose(m[:3, 3], [1.0, 1.5, -2.0])
    # Rotation 90 looks along +x; horizon 30 looks down.
    m = unshuffle.thor_pose((0.0, 0.0, 0.0), 90.0, 30.0)
    np.testing.assert_allclose(m[:3, 2], [math.sqrt(3) / 2, -0.5, 0.0], atol=1e-6)
    np.testing.assert_allclose(m[:3, 0], [0.0, 0.0, -1.0], atol=1e-6)


def token_files(d):
    return {p.name: p.read_bytes() for p in sorted(Path(d).iterdir())}


def test_sharded_perceive_merges_into_the_whole_set(tmp_path):
    episodes = DATA / "episodes"
    whole = tmp_path / "whole"
    q = unshuffle.perceive(episodes, whole, limit=4, backend="cpu")
    assert q["episodes"] == 4
    shards = [tmp_path / f"s{i}" for i in range(3)]
    for i, d in enumerate(shards):
        unshuffle.perceive(str(episodes), str(d), limit=4, shard=f"{i}/3", backend="cpu")
    unshuffle.merge([str(d) for d in reversed(shards)], str(tmp_path / "merged"))
    assert token_files(tmp_path / "merged") == token_files(whole)
    # And the command line's whole run is the same set.
    cli("perceive", "--episodes", episodes, "--limit", "4", "--out", tmp_path / "cli")
    assert token_files(tmp_path / "cli") == token_files(whole)
    with pytest.raises(unshuffle.UnshuffleError, match="shard"):
        unshuffle.perceive(episodes, tmp_path / "bad", shard=(3, 3))


def test_sample_returns_the_chains_arrays():
    out = unshuffle.sample(WEIGHTS, DATA / "tokens", sample_steps=10, chains=3, backend="cpu")
    b, nq = out["x0_mean"].shape[:2]
    assert out["x0"].shape == (b, 3, nq, 10)
    assert out["spread"].shape == (b, nq)
    assert out["assign"].shape[:2] == (b, nq)
    np.testing.assert_allclose(out["assign"].sum(-1)[out["assign"].sum(-1) > 0], 1.0, atol=1e-4)


def test_ray_example_perceives_shards_as_tasks(tmp_path):
    if os.environ.get("CI") != "true":
        pytest.importorskip("ray")
    sys.path.insert(0, str(Path(__file__).resolve().parents[1] / "examples"))
    import ray
    import ray_perceive

    ray_perceive.start_local_ray()
    try:
        qualities = ray_perceive.perceive_sharded(
            str(DATA / "episodes"), str(tmp_path / "merged"), shards=2, limit=4,
            scratch=str(tmp_path / "scratch"),
        )
    finally:
        ray.shutdown()
    assert [q["episodes"] for q in qualities] == [2, 2]
    unshuffle.perceive(DATA / "episodes", tmp_path / "whole", limit=4, backend="cpu")
    assert token_files(tmp_path / "merged") == token_files(tmp_path / "whole")
