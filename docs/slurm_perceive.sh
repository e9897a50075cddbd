#!/usr/bin/env bash
# Perceive a directory of episodes as a Slurm array job, one shard a task, then merge the
# shards' token sets (the set one `unshuffle perceive` writes, byte for byte):
#
#   sbatch --array=0-15 docs/slurm_perceive.sh EPISODES OUT
#   sbatch --dependency=afterok:JOBID --wrap "unshuffle merge OUT.shard-* --out OUT"
#
# Each task writes OUT.shard-I; shard I of N takes the I-th of N contiguous ranges of the
# episodes (in name order). The same works for eval (`--shard I/N --dump DIR`, then
# `unshuffle merge DIR...` prints the whole run's table) and gen (`--shard I/N --out DIR`).
#SBATCH --job-name=unshuffle-perceive
#SBATCH --cpus-per-task=8
#SBATCH --mem=16G
#SBATCH --time=02:00:00
#SBATCH --output=perceive-%A_%a.log
set -euo pipefail
episodes=$1
out=$2
i=${SLURM_ARRAY_TASK_ID:?run as an array job: sbatch --array=0-N-1}
n=${SLURM_ARRAY_TASK_COUNT:?run as an array job}
unshuffle perceive --episodes "$episodes" --shard "$i/$n" --out "$out.shard-$i"
