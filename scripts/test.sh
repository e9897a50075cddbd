#!/usr/bin/env bash
# Every test: the engine's (`cargo test`: kernels, pipeline, command line), then the Python
# package's, built by `pip install ./python` in a fresh virtual environment and held against
# the release command line (pytest; the Ray example on a local two-CPU cluster).
set -euo pipefail
cd "$(dirname "$0")/.."
cargo test --locked
cargo build --release --locked
venv=target/python-test-venv
rm -rf "$venv"
python3 -m venv "$venv"
"$venv/bin/pip" install -q --upgrade pip
"$venv/bin/pip" install -q "./python[test,ray]"
RAY_USAGE_STATS_ENABLED=0 "$venv/bin/python" -m pytest -q python/tests
