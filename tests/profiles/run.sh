#!/usr/bin/env bash
# Does the build profile change a result? The same small pipeline (a short PPO behaviour
# policy, a labeled Highway dataset of PPO + random episodes, RCI's return decomposition,
# BCQ-L on its costs, an online evaluation) from a dev and a release build of this
# checkout, on this machine, then every output compared byte for byte, stage by stage, so a
# difference names the first stage it appears in.
# `make profile-check`; needs `make setup`. Builds target/release/rci (about 15 min cold on
# 2 cores) besides target/debug/rci.
set -euo pipefail
cd "$(dirname "$0")/../.."
work="${1:-target/profile-check}"
rm -rf "$work"
mkdir -p "$work"
cargo build -q -p rci
cargo build -q -p rci --release
target="$(cd "${CARGO_TARGET_DIR:-target}" && pwd)"
for profile in debug release; do
    rci="$target/$profile/rci"
    out="$work/$profile"
    mkdir -p "$out"
    echo "== $profile: $("$rci" doctor | tr -d '\n ' | head -c 400)"
    # the same relative paths in both, so the records (run.json names its dataset) compare
    (
        cd "$out"
        "$rci" --log warn policy train --env highway --steps 4096 --seed 3 --out ppo \
            > ppo.txt
        "$rci" --log warn dataset generate --env highway --episodes 120 --seed 3 --ppo ppo \
            --out data.parquet > generate.txt
        "$rci" --log warn costs redistribute --dataset data.parquet --epochs 4 --seed 3 \
            --out rci.parquet > costs.txt
        "$rci" --log warn learn --dataset rci.parquet --updates 200 --eval-episodes 10 \
            --seed 3 --save run > learn.txt
    )
done
status=0
for f in $(cd "$work/debug/ppo" && ls | sed 's|^|ppo/|') data.parquet rci.parquet rci.decomp/model.safetensors rci.decomp/model.json learn.txt $(cd "$work/debug/run" && ls | sed 's|^|run/|'); do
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
