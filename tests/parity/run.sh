#!/usr/bin/env bash
# The full highway parity run (README.md in this folder): highway-env's own scenes plus our
# Rust-made and stress scenes, 40 steps each, then the deviation table. Python is slow
# (~4 policy steps/s per process): about 7 minutes on 2 cores.
set -euo pipefail
cd "$(dirname "$0")/../.."
PY="${RCI_PYTHON:-$HOME/.cache/rci/venv-py/bin/python}"
D="$PWD/tests/parity/out"
mkdir -p "$D"
"$PY" tests/parity/highway_parity.py gen --dir "$D"
RCI_PARITY_DIR="$D" cargo test -q -p rci-envs --release --lib -- highway::tests::parity_gen_rust_scenes --ignored
"$PY" tests/parity/highway_parity.py run-dir --dir "$D" --missing --jobs 2
RCI_PARITY_DIR="$D" cargo test -q -p rci-envs --release --lib -- highway::tests::parity_dump --ignored
"$PY" tests/parity/compare.py --dir "$D"
