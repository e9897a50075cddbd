#!/usr/bin/env bash
# The GPU check of the speed issue in one device call (about 6 minutes; a 15-minute lease
# leaves room to run it twice). Nothing is compiled there: the binaries are built here.
#
# Here, once a session (needs the network and a Rust toolchain):
#   bash benches/gpu.sh prepare
# then, through the device tool:
#   run(command="bash benches/gpu.sh", carry=["target/release/unshuffle", ".gpu", ".gl"],
#       timeout_s=580)
# (every step has its own timeout; they add up to 570 s, the usual run is far shorter).
#
# On the device it records, into $OUT/gpu.log and $OUT/*.json, with the card's name:
#   1. the kernel suite with the hardware GPU in place of the software adapter
#      (UNSHUFFLE_TEST_GPU=1): every kernel against the native backend and the f64 references,
#      within the suite's tolerances (the tests that run the command line are left out: the
#      test binary's unshuffle is not carried);
#   2. `bench kernels` and `bench chains` (small and paper, 64 / 1024 / 8192 chains) on the GPU,
#      each case beside PyTorch CUDA eager (`--against-pytorch`);
#   3. PyTorch with CUDA graphs for the paper model at 8192 chains and the small at 1024;
#   4. `eval` of 200 generated test episodes with --backend gpu.
set -uo pipefail
cd "$(dirname "$0")/.."

if [ "${1:-}" = prepare ]; then
    set -e
    mkdir -p .gpu
    grep -qx '/.gpu/' .git/info/exclude || echo /.gpu/ >>.git/info/exclude
    grep -qx '/.gl/' .git/info/exclude || echo /.gl/ >>.git/info/exclude
    cargo build --release --locked
    exe=$(cargo test --locked --test kernels --no-run 2>&1 |
        grep -o 'target/debug/deps/kernels-[0-9a-f]*' | tail -1)
    # Without debug information the suite is about a fifth of its size (the carry limit is
    # 64 MiB in all).
    strip -o .gpu/kernels "$exe"
    # The suite finds data/ through the path it was built in (CARGO_MANIFEST_DIR).
    pwd >.gpu/built_in
    cp ../shared/bench/pytorch_chains.py .gpu/
    if [ ! -d .gl ]; then
        mkdir -p .gl /tmp/amd64/partial
        o='-oAPT::Architecture=amd64 -oAPT::Architectures=amd64 -oDir::State::Lists=/tmp/amd64'
        # shellcheck disable=SC2086
        apt-get $o update -qq
        # shellcheck disable=SC2086
        (cd .gl && apt-get $o download libvulkan1 libegl1 libglvnd0 libopengl0 libgl1 libglx0 libgles2)
    fi
    du -sh .gpu .gl target/release/unshuffle
    exit 0
fi

out=${OUT:-/tmp/unshuffle-gpu}
mkdir -p "$out"
log="$out/gpu.log"
exec > >(tee "$log") 2>&1
step() { echo; echo "=== $* ($(date +%T))"; }

step "Vulkan loader"
for f in .gl/*.deb; do dpkg -x "$f" /; done
ldconfig
if ! ./target/release/unshuffle --backend gpu info >/dev/null 2>&1; then
    export VK_DRIVER_FILES=/usr/local/nvidia/share/vulkan/icd.d/nvidia_icd.json
fi
nvidia-smi --query-gpu=name,driver_version,memory.total --format=csv
./target/release/unshuffle --backend gpu info

step "kernel suite, hardware GPU against the native backend and f64 references"
# The suite finds data/ through the path it was built in.
built=$(cat .gpu/built_in)
if [ "$built" != "$PWD" ] && [ ! -e "$built" ]; then
    mkdir -p "$(dirname "$built")" && ln -s "$PWD" "$built"
fi
UNSHUFFLE_TEST_GPU=1 CI=true timeout 120 .gpu/kernels --test-threads 2 \
    --skip cli:: --skip recorded:: --skip shard:: --skip kill:: --skip fuzz:: --skip structure::
echo "kernel suite exit: $?"

step "bench kernels (gpu)"
timeout 45 ./target/release/unshuffle --backend gpu bench kernels --min-seconds 0.2 --json \
    >"$out/kernels.json"
echo "exit $?"; head -c 4000 "$out/kernels.json"

step "bench chains (gpu) beside PyTorch CUDA eager"
timeout 150 ./target/release/unshuffle --backend gpu bench chains --config small --config paper \
    --chains 64 --chains 1024 --chains 8192 --min-seconds 1 --against-pytorch python3 \
    --pytorch-script .gpu/pytorch_chains.py --pytorch-device cuda
echo "exit $?"

step "PyTorch CUDA graphs"
for case in "paper 8192" "paper 64" "small 1024" "small 8192"; do
    set -- $case
    timeout 30 python3 .gpu/pytorch_chains.py --config "$1" --chains "$2" --device cuda \
        --graphs --seconds 2 --json
done

step "eval, 200 test episodes, --backend gpu"
timeout 45 ./target/release/unshuffle --backend cpu gen --split test --episodes 200 --out /tmp/e200
timeout 90 ./target/release/unshuffle --backend gpu eval --episodes /tmp/e200 \
    --weights data/pointer.safetensors --method diffusion --method km-geometry --json \
    >"$out/eval200.json"
echo "exit $?"
python3 - "$out/eval200.json" <<'EOF'
import json, sys
for r in json.load(open(sys.argv[1])):
    s = r["summary"]
    print(r["method"], {k: s[k] for k in s if k in ("success", "fixed_strict")},
          "episodes/s", round(r["episodes_per_s"], 2))
EOF
step "done"
