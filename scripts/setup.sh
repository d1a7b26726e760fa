#!/usr/bin/env bash
# One-time, idempotent setup (a second run costs nothing):
#  * libtorch from the pinned PyPI wheel torch==2.11.0 (what tch 0.24 expects), installed into
#    a cache outside the repository, with the CUDA libraries it needs so the same build uses
#    a GPU when one is present;
#  * a Python venv for the test-time references only (highway-env 1.12.1 for parity,
#    pyarrow + pandas for Parquet interop, h5py/minari/DSRL/OSRL for the dataset exports,
#    grpcio and safetensors for the policy-serving examples);
#    nothing of the product runs Python;
#  * .cargo/config.toml (git-ignored) telling cargo where libtorch is and baking its
#    library path into every binary's rpath, so no environment variable is ever needed.
set -euo pipefail

TORCH_VERSION=2.11.0
CACHE="${RCI_CACHE:-${XDG_CACHE_HOME:-$HOME/.cache}/rci}"
TORCH_DIR="$CACHE/torch-$TORCH_VERSION"
VENV="$CACHE/venv-py"
ROOT="$(cd "$(dirname "${BASH_SOURCE[0]}")/.." && pwd)"
PY="${PYTHON:-python3}"

say() { printf '[setup] %s\n' "$*" >&2; }

command -v cargo >/dev/null || { say "cargo is missing: install Rust (rustup) first"; exit 1; }
command -v "$PY" >/dev/null || { say "$PY is missing: install Python 3.10+ with pip"; exit 1; }
mkdir -p "$CACHE"

# --- libtorch -------------------------------------------------------------------------
if [ ! -f "$TORCH_DIR/.complete" ]; then
    say "installing torch==$TORCH_VERSION (libtorch for tch) into $TORCH_DIR; about 4.6 GB, once"
    tmp="$TORCH_DIR.partial.$$"
    rm -rf "$tmp"
    "$PY" -m pip install --quiet --disable-pip-version-check --no-warn-script-location \
        --target "$tmp" "torch==$TORCH_VERSION"
    [ -f "$tmp/torch/lib/libtorch_cpu.so" ] || { say "the torch wheel has no torch/lib/libtorch_cpu.so"; exit 1; }
    rm -rf "$TORCH_DIR"
    mv "$tmp" "$TORCH_DIR"   # atomic: a half-finished install never looks complete
    touch "$TORCH_DIR/.complete"
else
    say "libtorch $TORCH_VERSION already installed in $TORCH_DIR"
fi
LIBTORCH="$TORCH_DIR/torch"

# --- Python references for tests --------------------------------------------------------
REQS="highway-env==1.12.1 gymnasium==1.4.0 numpy pyarrow pandas h5py minari==0.5.4 pillow tqdm scipy pyyaml kubernetes-validate==1.37.0 grpcio==1.76.0 grpcio-tools==1.76.0 safetensors==0.7.0 absl-py packaging"
# DSRL's loader and OSRL's dataset code, for the interop tests. Without their dependencies:
# they pin wandb and scipy~=1.10 (no wheel for this Python), and what their dataset paths
# import is above (OSRL's torch is the libtorch wheel, put on sys.path by the test).
# rliable and arch for the stats cross-check (services/rci-eval/tests/rliable.rs): rliable
# pins arch<8 and seaborn; its metrics and library modules need only numpy, scipy, absl-py
# and arch.bootstrap (numpy, scipy, pandas, packaging), and arch 7's package __init__ fails
# to import under pandas 3, which tests/interop/rliable_check.py works around.
NODEPS="dsrl==0.1.0 osrl-lib==0.1.0 rliable==1.2.0 arch==7.2.0"
STAMP="$REQS | $NODEPS"
if [ ! -f "$VENV/.complete" ] || [ "$(cat "$VENV/.complete")" != "$STAMP" ]; then
    say "creating the test-reference venv in $VENV ($STAMP)"
    rm -rf "$VENV"
    "$PY" -m venv "$VENV"
    "$VENV/bin/python" -m pip install --quiet --disable-pip-version-check $REQS
    "$VENV/bin/python" -m pip install --quiet --disable-pip-version-check --no-deps $NODEPS
    echo "$STAMP" > "$VENV/.complete"
else
    say "test-reference venv ready in $VENV"
fi

# --- cargo configuration ----------------------------------------------------------------
mkdir -p "$ROOT/.cargo"
cfg="$ROOT/.cargo/config.toml"
new=$(cat <<TOML
# Written by scripts/setup.sh; machine-specific, git-ignored.
[env]
LIBTORCH = "$LIBTORCH"
RCI_PYTHON = "$VENV/bin/python"

[target.x86_64-unknown-linux-gnu]
rustflags = ["-C", "link-arg=-Wl,-rpath,$LIBTORCH/lib"]

[target.aarch64-unknown-linux-gnu]
rustflags = ["-C", "link-arg=-Wl,-rpath,$LIBTORCH/lib"]
TOML
)
if [ ! -f "$cfg" ] || [ "$(cat "$cfg")" != "$new" ]; then
    printf '%s\n' "$new" > "$cfg"
    say "wrote $cfg"
fi
say "ready"
