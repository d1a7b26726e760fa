#!/usr/bin/env bash
# The local cluster in one command: `[LEARNERS=N] bash deploy/cluster.sh up|down|ps|logs|learners`.
# `up` builds the image from this checkout (deploy/build-image.sh; no registry), starts the
# compose project and waits until every service reports healthy.
set -euo pipefail
cd "$(dirname "$0")"
PROJECT=${RCI_COMPOSE_PROJECT:-rci}
compose() { docker-compose -p "$PROJECT" -f docker-compose.yml "$@"; }

# Ready: every container of the project running, and healthy where it has a health check
# (the shared-namespaces holder has none). Reads `name status health` lines on stdin.
ready() {
  local lines
  lines=$(cat)
  [ -n "$lines" ] && ! awk '$2 != "running" || ($3 != "healthy" && $3 != "none")' <<< "$lines" | grep -q .
}

states() {
  local ids
  ids=$(docker ps -aq --filter "label=com.docker.compose.project=$PROJECT")
  [ -n "$ids" ] || return 0
  # shellcheck disable=SC2086
  docker inspect --format '{{.Name}} {{.State.Status}} {{if .State.Health}}{{.State.Health.Status}}{{else}}none{{end}}' $ids
}

# LEARNERS=N: N learner replicas (1 to 16), each on its own host port of 50054-50069.
LEARNERS=${LEARNERS:-1}
if ! [[ "$LEARNERS" =~ ^[0-9]+$ ]] || [ "$LEARNERS" -lt 1 ] || [ "$LEARNERS" -gt 16 ]; then
  echo "LEARNERS=$LEARNERS: a number of learner replicas from 1 to 16 expected" >&2
  exit 2
fi
if [ "$LEARNERS" -gt 1 ]; then
  base=${RCI_POLICY_PORT:-50054}
  export RCI_POLICY_PORT=$base RCI_POLICY_PORT_RANGE=-$((base + LEARNERS - 1))
  # one replica's metrics stay on 9466; more would run into the actors' 9467 and 9468
  export RCI_METRICS_PORT_LEARNER=9480 RCI_METRICS_PORT_LEARNER_RANGE=-$((9480 + LEARNERS - 1))
fi

# The learner replicas' host addresses, comma-separated (for `rci sweep|protocol --cluster`).
learners() {
  local n addrs="" a
  n=$(docker ps -q --filter "label=com.docker.compose.project=$PROJECT" \
        --filter "label=com.docker.compose.service=learner" | wc -l)
  for i in $(seq 1 "$n"); do
    a=$(compose port --index="$i" learner 50054)
    addrs="${addrs:+$addrs,}http://$a"
  done
  echo "$addrs"
}

case "${1:-up}" in
  up)
    bash build-image.sh
    compose up -d --scale learner="$LEARNERS"
    echo "waiting for the services to report healthy..."
    for _ in $(seq 1 90); do
      s=$(states)
      if ready <<< "$s"; then
        echo "$s"
        echo "cluster up: coordinator at http://127.0.0.1:${RCI_PORT:-50051}; learners at $(learners)"
        exit 0
      fi
      sleep 2
    done
    echo "$s"
    echo "services did not become healthy; see: bash deploy/cluster.sh logs" >&2
    exit 1
    ;;
  ready) ready ;;  # the readiness rule alone, for tests/e2e/tests/deploy_scripts.rs
  learners) learners ;;
  down) compose down -v ;;
  ps) compose ps ;;
  logs) compose logs --tail=200 ;;
  *) echo "usage: [LEARNERS=N] $0 up|down|ps|logs|learners" >&2; exit 2 ;;
esac
