#!/usr/bin/env bash
# Coverage-guided fuzzing of rci-fuzz's targets with cargo-fuzz (libFuzzer), on nightly.
#
#   scripts/fuzz.sh [SECONDS_PER_TARGET] [TARGET...]      # default: 60 s each, every target
#   FUZZ_RUNS=N scripts/fuzz.sh [TARGET...]               # N inputs each, seed 1: repeatable
#
# FUZZ_RUNS is what CI runs: the same binary from the same seeds then tries the same inputs
# every time, so a CI failure reproduces here and a pass does not depend on luck or on how
# fast the machine is. The time-bounded form explores (a random seed each run).
#
# Installs cargo-fuzz into ~/.cache/rci/tools once; builds into ~/.cache/rci/fuzz-target.
# The corpus grows in fuzz/corpus/<target>/ (seeded by rci-fuzz-seeds), crashes land in
# fuzz/artifacts/<target>/ and fail the run. Without a nightly toolchain it says so and
# stops: the stable test suite replays every target anyway (services/rci-fuzz/tests).
set -euo pipefail
cd "$(dirname "$0")/.."
runs="${FUZZ_RUNS:-}"
if [ -z "$runs" ]; then
    secs="${1:-60}"
    shift || true
    budget=(-max_total_time="$secs")
else
    budget=(-runs="$runs" -seed=1)
fi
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
# seeds from the stable build (rci-fuzz links no libtorch); `--bin` without `-p` resolves
# features over the whole workspace, as the image build does, so a cold CI reuses that build
# instead of compiling arrow, parquet and tonic again for rci-fuzz's own feature set
cargo run -q --bin rci-fuzz-seeds -- fuzz/corpus
found=0
for t in "${targets[@]}"; do
    limit=("${budget[@]}")
    if [ -n "$runs" ] && [ "$t" = parquet ]; then
        # each input is a whole file read (about 740 inputs/s here, against 5,000-33,000 for
        # the others): a tenth as many keeps it near a minute (the same seed's first inputs)
        limit=(-runs="$((runs / 10))" -seed=1)
    fi
    echo "fuzz: $t (${limit[*]})"
    # the corpus, then every input once found (read only: a fixed bug stays fixed);
    # -rss_limit_mb: more than this for one input is a finding
    corpora=("fuzz/corpus/$t")
    [ -d "fuzz/regressions/$t" ] && corpora+=("fuzz/regressions/$t")
    if ! cargo +nightly fuzz run --fuzz-dir fuzz --target-dir "$cache/fuzz-target" \
        "$t" "${corpora[@]}" -- "${limit[@]}" -rss_limit_mb=4096 -timeout=10 \
        -print_final_stats=1 2>&1 | tail -n 25; then
        found=1
    fi
    if compgen -G "fuzz/artifacts/$t/*" > /dev/null; then
        echo "fuzz: $t found inputs that fail: fuzz/artifacts/$t/"
        found=1
    fi
done
exit $found
