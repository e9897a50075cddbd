#!/usr/bin/env bash
# `bench render` of this checkout against an earlier revision's binary, runs alternating so a
# busy machine slows both alike (the rate here varies 20-30% from run to run).
#   bash benches/render_vs.sh [REV] [RUNS]
# REV defaults to b6d4f01, the renderer before issue 31. The earlier binary is built once in a
# worktree and kept under target/render-vs/.
set -euo pipefail
rev=${1:-b6d4f01}
runs=${2:-5}
root=$(git rev-parse --show-toplevel)
cd "$root"
old="$root/target/render-vs/$rev/unshuffle"
if [ ! -x "$old" ]; then
  tree=$(mktemp -d)
  git worktree add --detach "$tree" "$rev" >/dev/null
  (cd "$tree" && cargo build --release --locked --target-dir "$root/target/render-vs/target")
  mkdir -p "$(dirname "$old")"
  cp "$root/target/render-vs/target/release/unshuffle" "$old"
  git worktree remove --force "$tree"
fi
cargo build --release --locked
new="$root/target/release/unshuffle"
rate() { grep -o '[0-9.]* M rays/s' | sed -n "$1p" | cut -d' ' -f1; }
for i in $(seq "$runs"); do
  a=$("$old" --backend cpu bench render | rate 1)
  b=$("$new" --backend cpu bench render | rate 2)
  echo "run $i: $rev $a M rays/s, this checkout (tiles) $b M rays/s: $(echo "scale=2; $b / $a" | bc)x"
done
