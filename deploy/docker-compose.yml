# The RCI local cluster: coordinator, two actors, redistributor, learner.
#
#   bash deploy/cluster.sh up          # build the image (no registry needed) and start
#   target/release/rci job submit --addr http://127.0.0.1:50051 --env reach --episodes 512 --watch
#   bash deploy/cluster.sh down
#
# Every container runs the one locally built image `rci:local` (deploy/build-image.sh).
# Shared memory (iceoryx2) works across containers because they share one IPC namespace
# (/dev/shm, owned by the coordinator container) and one iceoryx2 directory (/tmp/iceoryx2, a
# named volume); they also share the coordinator's PID namespace so iceoryx2 can tell a dead
# node from a live one and clean up after a killed container. Actors hand their shards to the
# redistributor through that shared memory (RCI_BULK_PATH=shm); an actor on another host would
# set RCI_BULK_PATH=grpc, which the redistributor accepts as well.
version: "2.4"

x-service: &service
  image: ${RCI_IMAGE:-rci:local}
  restart: unless-stopped
  init: true
  stop_grace_period: 30s
  environment: &env
    RCI_LOG: info
  volumes:
    - iceoryx2:/tmp/iceoryx2

services:
  coordinator:
    <<: *service
    entrypoint: ["/usr/local/bin/rci-coordinator"]
    ipc: shareable
    environment:
      <<: *env
      RCI_LISTEN: 0.0.0.0:50051
      RCI_DATA_DIR: /data
      RCI_REDISTRIBUTOR: http://redistributor:50053
      RCI_LEARNER: http://learner:50054
      # A killed actor's shard is re-issued after this long without a heartbeat.
      RCI_LEASE_TTL_S: "10"
      RCI_HEARTBEAT_S: "2"
    volumes:
      - iceoryx2:/tmp/iceoryx2
      - jobs:/data
    ports:
      - "127.0.0.1:${RCI_PORT:-50051}:50051"
    healthcheck:
      test: ["CMD", "/usr/local/bin/rci-probe", "http://127.0.0.1:50051"]
      interval: 5s
      timeout: 3s
      retries: 20

  redistributor:
    <<: *service
    entrypoint: ["/usr/local/bin/rci-redistributor"]
    ipc: "service:coordinator"
    pid: "service:coordinator"
    environment:
      <<: *env
      RCI_LISTEN: 0.0.0.0:50053
      RCI_SPOOL_DIR: /data/spool
      RCI_BULK_PATH: shm
      RCI_SHM_PREFIX: rci-cluster
    volumes:
      - iceoryx2:/tmp/iceoryx2
      - spool:/data
    depends_on:
      - coordinator
    healthcheck:
      test: ["CMD", "/usr/local/bin/rci-probe", "http://127.0.0.1:50053"]
      interval: 5s
      timeout: 3s
      retries: 20

  learner:
    <<: *service
    entrypoint: ["/usr/local/bin/rci-learner"]
    ipc: "service:coordinator"
    pid: "service:coordinator"
    environment:
      <<: *env
      RCI_LISTEN: 0.0.0.0:50054
      RCI_DATA_DIR: /learner
      # Datasets the learner may read: the coordinator's job outputs.
      RCI_DATASET_ROOT: /data
    volumes:
      - iceoryx2:/tmp/iceoryx2
      - jobs:/data:ro
      - learner:/learner
    depends_on:
      - coordinator
    healthcheck:
      test: ["CMD", "/usr/local/bin/rci-probe", "http://127.0.0.1:50054"]
      interval: 5s
      timeout: 3s
      retries: 20

  actor-1: &actor
    <<: *service
    entrypoint: ["/usr/local/bin/rci-actor"]
    ipc: "service:coordinator"
    pid: "service:coordinator"
    environment:
      <<: *env
      RCI_LISTEN: 0.0.0.0:50052
      RCI_COORDINATOR: http://coordinator:50051
      RCI_REDISTRIBUTOR: http://redistributor:50053
      RCI_NAME: actor-1
      RCI_THREADS: "1"
      RCI_BULK_PATH: shm
      RCI_SHM_PREFIX: rci-cluster
    depends_on:
      - coordinator
      - redistributor
    healthcheck:
      test: ["CMD", "/usr/local/bin/rci-probe", "http://127.0.0.1:50052"]
      interval: 5s
      timeout: 3s
      retries: 20

  actor-2:
    <<: *actor
    environment:
      <<: *env
      RCI_LISTEN: 0.0.0.0:50052
      RCI_COORDINATOR: http://coordinator:50051
      RCI_REDISTRIBUTOR: http://redistributor:50053
      RCI_NAME: actor-2
      RCI_THREADS: "1"
      RCI_BULK_PATH: shm
      RCI_SHM_PREFIX: rci-cluster

volumes:
  iceoryx2:
  jobs:
  spool:
  learner:
