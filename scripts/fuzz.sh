#!/usr/bin/env bash
# Coverage-guided fuzzing of rci-fuzz's targets with cargo-fuzz (libFuzzer), on nightly.
#
#   scripts/fuzz.sh [SECONDS_PER_TARGET] [TARGET...]      # default: 60 s each, every target
#
# Installs cargo-fuzz into ~/.cache/rci/tools once; builds into ~/.cache/rci/fuzz-target.
# The corpus grows in fuzz/corpus/<target>/ (seeded by rci-fuzz-seeds), crashes land in
# fuzz/artifacts/<target>/ and fail the run. Without a nightly toolchain it says so and
# stops: the stable test suite replays every target anyway (services/rci-fuzz/tests).
set -euo pipefail
cd "$(dirname "$0")/.."
secs="${1:-60}"
shift || true
targets=("$@")
[ ${#targets[@]} -gt 0 ] || targets=(chunks wire parquet env_config scene)

if ! cargo +nightly --version > /dev/null 2>&1; then
    echo "fuzz: no nightly toolchain here, skipped (cargo-fuzz needs nightly's sanitizer flags)"
    exit 0
fi
cache="$HOME/.cache/rci"
tools="$cache/tools"
if [ ! -x "$tools/bin/cargo-fuzz" ]; then
    echo "fuzz: installing cargo-fuzz into $tools (once)"
    cargo install cargo-fuzz --version 0.13.1 --locked --root "$tools"
fi
export PATH="$tools/bin:$PATH"
cp Cargo.lock fuzz/Cargo.lock
# seeds from the stable build (rci-fuzz links no libtorch)
cargo run -q -p rci-fuzz --bin rci-fuzz-seeds -- fuzz/corpus
found=0
for t in "${targets[@]}"; do
    echo "fuzz: $t for ${secs}s"
    # -rss_limit_mb: the Parquet reader may allocate what a hostile footer asks for, up to
    # its own limits; more than this is a finding
    if ! cargo +nightly fuzz run --fuzz-dir fuzz --target-dir "$cache/fuzz-target" \
        "$t" "fuzz/corpus/$t" -- -max_total_time="$secs" -rss_limit_mb=4096 -timeout=10 \
        -print_final_stats=1 2>&1 | tail -n 25; then
        found=1
    fi
    if compgen -G "fuzz/artifacts/$t/*" > /dev/null; then
        echo "fuzz: $t found inputs that fail: fuzz/artifacts/$t/"
        found=1
    fi
done
exit $found
