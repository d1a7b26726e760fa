#!/usr/bin/env bash
# One sweep cell trained three ways on this host, the same work each time: here (`rci sweep`,
# libtorch's threads), on one learner with 2 threads, and on two learners with 1 thread each
# (`rci sweep --cluster`), every other round in reverse order so that drift in a shared
# machine's speed favours none. Prints wall and phase times per configuration; see
# docs/CLUSTER.md#one-or-two-learners-on-this-host-and-n-machines.
#
#   cargo build --workspace --bins && bash scripts/bench-cluster-sweep.sh
#   B=target/release ROUNDS="1 2 3" UPD=300 bash scripts/bench-cluster-sweep.sh
set -euo pipefail
cd "$(dirname "$0")/.."
B=${B:-target/debug}          # where rci and rci-learner are
M=${M:-out/bench-cluster-sweep}
UPD=${UPD:-150}               # BCQ-L updates per run
SEEDS=${SEEDS:-8}
PCT=${PCT:-50}
STACK=${STACK:-6}
PORT=${PORT:-50161}           # the learners listen on PORT, PORT+1, PORT+2
mkdir -p "$M/empty"
if [ ! -f "$M/run/config.json" ]; then
  echo "making the datasets: $M/run"
  "$B/rci" run --env highway --episodes 400 --ppo-steps 20000 --updates 10 --seeds 1 \
    --eval-episodes 4 --methods vanilla,sparse,uniform,rci --out "$M/run" > "$M/run.log" 2>&1
fi
sweep() {
  local name=$1; shift
  local t0 t1
  t0=$(date +%s.%N)
  "$B/rci" sweep --run "$M/run" --out "$M/$name" --updates "$UPD" --seeds "$SEEDS" \
    --percentiles "$PCT" --eval-episodes 20 --fresh-eval-episodes 20 --stack-runs "$STACK" \
    "$@" > "$M/$name.log" 2>&1
  t1=$(date +%s.%N)
  python3 - "$M/$name/sweep.json" "$name" "$t0" "$t1" <<'PY'
import json, sys
r = json.load(open(sys.argv[1]))
t = r["times"]
print(f"{sys.argv[2]:>16}: wall {float(sys.argv[4]) - float(sys.argv[3]):7.1f} s, training "
      f"{t['train']:7.1f} s, selection eval {t['selection_eval']:5.1f} s, fresh eval "
      f"{t['fresh_eval']:5.1f} s, {r['distinct_runs']} runs ({r['cached_runs']} cached)")
PY
}
learner() { # port threads dir
  OMP_NUM_THREADS=$2 OMP_WAIT_POLICY=PASSIVE RCI_LISTEN=127.0.0.1:$1 RCI_DATA_DIR=$3 \
    RCI_DATASET_ROOT="$M/empty" RCI_LOG=warn "$B/rci-learner" > "$3.log" 2>&1 &
  echo $!
}
for round in ${ROUNDS:-1 2}; do
  order=${CONFIGS:-here one two}
  [ $((round % 2)) -eq 0 ] && order=$(echo "$order" | tr ' ' '\n' | tac | tr '\n' ' ')
  for cfg in $order; do
    tag=$cfg-$round-$(date +%s)
    case $cfg in
      here) sweep "$tag" ;;
      one)
        p=$(learner "$PORT" 2 "$M/l-$tag"); sleep 3
        sweep "$tag" --cluster "http://127.0.0.1:$PORT"
        kill "$p"; wait "$p" 2>/dev/null || true ;;
      two)
        p1=$(learner $((PORT + 1)) 1 "$M/l1-$tag"); p2=$(learner $((PORT + 2)) 1 "$M/l2-$tag"); sleep 3
        sweep "$tag" --cluster "http://127.0.0.1:$((PORT + 1)),http://127.0.0.1:$((PORT + 2))"
        kill "$p1" "$p2"; wait "$p1" "$p2" 2>/dev/null || true ;;
    esac
  done
done
