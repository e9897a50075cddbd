"""Perceive a directory of episodes in shards as Ray tasks, then merge the shards' token sets.

    python examples/ray_perceive.py EPISODES OUT [--shards N] [--limit N]

Each task runs `unshuffle.perceive(..., shard=(i, N))` into a directory of its own; the merged
set in OUT is the one a single `unshuffle perceive` writes, byte for byte. On a cluster, call
`ray.init(address="auto")` instead of the local cluster started here.
"""

import argparse
import os
import tempfile

import ray

import unshuffle


@ray.remote
def perceive_shard(episodes, out, index, count, limit):
    """One shard's token set; returns its directory and the perception quality."""
    quality = unshuffle.perceive(episodes, out, shard=(index, count), limit=limit, backend="cpu")
    return out, quality


def perceive_sharded(episodes, out, shards, limit=None, scratch=None):
    """Perceives `episodes` in `shards` Ray tasks and merges their token sets into `out`."""
    scratch = scratch or tempfile.mkdtemp(prefix="unshuffle-shards-")
    tasks = [
        perceive_shard.remote(episodes, os.path.join(scratch, f"shard{i}"), i, shards, limit)
        for i in range(shards)
    ]
    results = ray.get(tasks)
    unshuffle.merge([d for d, _ in results], out)
    return [q for _, q in results]


def start_local_ray():
    """A Ray cluster on this machine only, quiet: no usage statistics, no dashboard."""
    os.environ.setdefault("RAY_USAGE_STATS_ENABLED", "0")
    ray.init(
        num_cpus=2,
        include_dashboard=False,
        _node_ip_address="127.0.0.1",
        log_to_driver=False,
        logging_level="warning",
    )


def main():
    p = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    p.add_argument("episodes")
    p.add_argument("out")
    p.add_argument("--shards", type=int, default=2)
    p.add_argument("--limit", type=int)
    a = p.parse_args()
    start_local_ray()
    try:
        qualities = perceive_sharded(a.episodes, a.out, a.shards, a.limit)
    finally:
        ray.shutdown()
    n = sum(q["episodes"] for q in qualities)
    print(f"{n} episodes perceived in {a.shards} Ray tasks; merged token set in {a.out}")


if __name__ == "__main__":
    main()
