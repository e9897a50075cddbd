#!/bin/bash
# Validation-loss and validation-Success curves of a training run (the results issue).
#
#   docs/training/curves.sh NAME TRAIN_TOKENS VAL_TOKENS VAL_EPISODES OUT_DIR [train options]
#
# Trains NAME in chunks of 500 steps up to 5000 (each chunk a `--resume`, which continues
# bit for bit: the chunked run is the uninterrupted one), and after each chunk evaluates the
# weights on the validation episodes from their tokens (diffusion rows only, 8 chains x 20
# steps). Writes OUT_DIR/NAME.safetensors (+ .best, .loss.jsonl, .loss.png) and
# OUT_DIR/eval_STEP.json; `docs/training/curves.py OUT_DIR NAME` then draws both curves.
# Example (the shipped pointer model): curves.sh pointer TT VT TUNE /tmp/cv/pointer
#   --decoder pointer --seed 1
set -euo pipefail
name=$1 train=$2 val=$3 episodes=$4 out=$5
shift 5
U=${UNSHUFFLE:-target/release/unshuffle}
mkdir -p "$out"
for s in 500 1000 1500 2000 2500 3000 3500 4000 4500 5000; do
  resume=()
  [ "$s" -gt 500 ] && resume=(--resume)
  "$U" --backend cpu train --data "$train" --val "$val" --steps "$s" \
    --out "$out/$name.safetensors" "${resume[@]}" "$@"
  "$U" --backend cpu eval --episodes "$episodes" --tokens "$val" \
    --weights "$out/$name.safetensors" --method diffusion --chains 8 --sample-steps 20 \
    --json > "$out/eval_$s.json"
done
