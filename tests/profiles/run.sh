#!/usr/bin/env bash
# Does the build profile change a result? The same small pipeline (a labeled Highway
# dataset, RCI's return decomposition, BCQ-L on its costs, an online evaluation) from a dev
# and a release build of this checkout, on this machine, then every output compared byte for
# byte, stage by stage, so a difference names the first stage it appears in.
# `make profile-check`; needs `make setup`. Builds target/release/rci (about 15 min cold on
# 2 cores) besides target/debug/rci.
set -euo pipefail
cd "$(dirname "$0")/../.."
work="${1:-target/profile-check}"
rm -rf "$work"
mkdir -p "$work"
cargo build -q -p rci
cargo build -q -p rci --release
for profile in debug release; do
    rci="${CARGO_TARGET_DIR:-target}/$profile/rci"
    out="$work/$profile"
    mkdir -p "$out"
    echo "== $profile: $("$rci" doctor | tr -d '\n ' | head -c 400)"
    "$rci" --log warn dataset generate --env highway --episodes 120 --seed 3 --out "$out/data.parquet"
    "$rci" --log warn costs redistribute --dataset "$out/data.parquet" --epochs 4 --seed 3 \
        --out "$out/rci.parquet"
    "$rci" --log warn learn --dataset "$out/rci.parquet" --updates 200 --eval-episodes 10 \
        --seed 3 --save "$out/run" > "$out/learn.txt"
done
status=0
for f in data.parquet rci.parquet learn.txt $(cd "$work/debug/run" && ls | sed 's|^|run/|'); do
    if cmp -s "$work/debug/$f" "$work/release/$f"; then
        echo "same   $f"
    else
        echo "DIFFER $f"
        status=1
    fi
done
if [ "$status" -eq 0 ]; then
    echo "profile-check: dev and release builds give byte-identical outputs"
else
    echo "profile-check: the builds differ (the first DIFFER line is where it starts)"
fi
exit "$status"
