#!/usr/bin/env bash
# The local cluster in one command: `bash deploy/cluster.sh up|down|ps|logs`.
# `up` builds the image from this checkout (deploy/build-image.sh; no registry), starts the
# compose project and waits until every service reports healthy.
set -euo pipefail
cd "$(dirname "$0")"
PROJECT=${RCI_COMPOSE_PROJECT:-rci}
compose() { docker-compose -p "$PROJECT" -f docker-compose.yml "$@"; }

case "${1:-up}" in
  up)
    bash build-image.sh
    compose up -d
    echo "waiting for the services to report healthy..."
    for _ in $(seq 1 90); do
      states=$(docker ps --filter "label=com.docker.compose.project=$PROJECT" --format '{{.Names}} {{.Status}}')
      if [ -n "$states" ] && ! grep -qv "(healthy)" <<< "$states"; then
        echo "$states"
        echo "cluster up: coordinator at http://127.0.0.1:${RCI_PORT:-50051}"
        exit 0
      fi
      sleep 2
    done
    echo "$states"
    echo "services did not become healthy; see: bash deploy/cluster.sh logs" >&2
    exit 1
    ;;
  down) compose down -v ;;
  ps) compose ps ;;
  logs) compose logs --tail=200 ;;
  *) echo "usage: $0 up|down|ps|logs" >&2; exit 2 ;;
esac
