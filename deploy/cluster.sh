#!/usr/bin/env bash
# The local cluster in one command: `bash deploy/cluster.sh up|down|ps|logs`.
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

case "${1:-up}" in
  up)
    bash build-image.sh
    compose up -d
    echo "waiting for the services to report healthy..."
    for _ in $(seq 1 90); do
      s=$(states)
      if ready <<< "$s"; then
        echo "$s"
        echo "cluster up: coordinator at http://127.0.0.1:${RCI_PORT:-50051}"
        exit 0
      fi
      sleep 2
    done
    echo "$s"
    echo "services did not become healthy; see: bash deploy/cluster.sh logs" >&2
    exit 1
    ;;
  ready) ready ;;  # the readiness rule alone, for tests/e2e/tests/deploy_scripts.rs
  down) compose down -v ;;
  ps) compose ps ;;
  logs) compose logs --tail=200 ;;
  *) echo "usage: $0 up|down|ps|logs" >&2; exit 2 ;;
esac
