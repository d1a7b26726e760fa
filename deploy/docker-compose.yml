# The RCI local cluster: coordinator, two actors, redistributor, learner.
#
#   bash deploy/cluster.sh up          # build the image (no registry needed) and start
#   target/release/rci job submit --addr http://127.0.0.1:50051 --env reach --episodes 512 --watch
#   bash deploy/cluster.sh down
#
# Every container runs the one locally built image `rci:local` (deploy/build-image.sh).
# Shared memory (iceoryx2) works across containers because they share one IPC namespace
# (/dev/shm) and one iceoryx2 directory (/tmp/iceoryx2, a named volume); they also share one
# PID namespace so iceoryx2 can tell a dead node from a live one and clean up after a killed
# container. Both namespaces belong to `namespaces`, a container that does nothing else
# (`rci-probe --hold`, like Kubernetes' pause container), so any service can crash and come
# back without taking the others down. Actors hand their shards to the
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
    # Prometheus /metrics of every service: over the compose network (coordinator:9464, ...)
    # and published on the host at 127.0.0.1:9464-9468 (see each service's ports)
    RCI_METRICS_LISTEN: 0.0.0.0:9464
    # Five services share this host's cores: libtorch's OpenMP threads sleep instead of
    # spinning at barriers, and each service runs one intra-op thread unless told otherwise.
    # With the defaults (spin, one thread per core) a learner training beside another busy
    # process fell from tens of updates/s to under 2 (measured in the compose crash test).
    OMP_WAIT_POLICY: PASSIVE
    OMP_NUM_THREADS: ${RCI_TORCH_THREADS:-1}
    # glibc gives every thread that allocates its own malloc arena (up to 8 per core) and
    # rarely returns their free pages: a service's RSS then depends on which threads did the
    # work, not on what it holds. Two arenas keep it a function of the work (chaos soak).
    MALLOC_ARENA_MAX: "2"
    # oneDNN (libtorch's CPU kernels) caches one primitive per LSTM and GEMM shape, 1024 by
    # default: a redistributor fitting RCI on jobs of new episode lengths grew by about 1 MiB
    # a job (180 -> 255 MiB over 54 jobs, the soak found it). 16 holds one fit's shapes:
    # 30 fits took 37 s against 36 s with the default, and RSS stayed flat.
    ONEDNN_PRIMITIVE_CACHE_CAPACITY: "16"
  volumes:
    - iceoryx2:/tmp/iceoryx2

services:
  # Owns the IPC and PID namespaces the services share; it runs nothing that can fail.
  namespaces:
    image: ${RCI_IMAGE:-rci:local}
    restart: unless-stopped
    init: true
    stop_grace_period: 5s
    entrypoint: ["/usr/local/bin/rci-probe", "--hold"]
    ipc: shareable

  coordinator:
    <<: *service
    entrypoint: ["/usr/local/bin/rci-coordinator"]
    ipc: "service:namespaces"
    pid: "service:namespaces"
    depends_on:
      - namespaces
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
      # /metrics for a Prometheus on the host (every service's in turn: 9464-9468)
      - "127.0.0.1:${RCI_METRICS_PORT_COORDINATOR:-9464}:9464"
    healthcheck:
      test: ["CMD", "/usr/local/bin/rci-probe", "http://127.0.0.1:50051"]
      interval: 5s
      timeout: 3s
      retries: 20

  redistributor:
    <<: *service
    entrypoint: ["/usr/local/bin/rci-redistributor"]
    ipc: "service:namespaces"
    pid: "service:namespaces"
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
      - namespaces
      - coordinator
    ports:
      - "127.0.0.1:${RCI_METRICS_PORT_REDISTRIBUTOR:-9465}:9464"
    healthcheck:
      test: ["CMD", "/usr/local/bin/rci-probe", "http://127.0.0.1:50053"]
      interval: 5s
      timeout: 3s
      retries: 20

  learner:
    <<: *service
    entrypoint: ["/usr/local/bin/rci-learner"]
    ipc: "service:namespaces"
    pid: "service:namespaces"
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
      - namespaces
      - coordinator
    ports:
      # rci.v1.Learner (`rci sweep|protocol --cluster`) and rci.v1.Policy (Act, Describe) of
      # every finished run, for clients on this host. `LEARNERS=N bash deploy/cluster.sh up`
      # runs N replicas, each on a port of a range (`deploy/cluster.sh learners` lists them)
      # and its metrics on 9480-9495; the replicas share the `learner` volume, so any of them
      # resumes a run another one checkpointed.
      # (the _RANGE variables are empty for one replica, `-<last port>` for more)
      - "127.0.0.1:${RCI_POLICY_PORT:-50054}${RCI_POLICY_PORT_RANGE:-}:50054"
      - "127.0.0.1:${RCI_METRICS_PORT_LEARNER:-9466}${RCI_METRICS_PORT_LEARNER_RANGE:-}:9464"
    healthcheck:
      test: ["CMD", "/usr/local/bin/rci-probe", "http://127.0.0.1:50054"]
      interval: 5s
      timeout: 3s
      retries: 20

  actor-1: &actor
    <<: *service
    entrypoint: ["/usr/local/bin/rci-actor"]
    ipc: "service:namespaces"
    pid: "service:namespaces"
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
      - namespaces
      - coordinator
      - redistributor
    ports:
      - "127.0.0.1:${RCI_METRICS_PORT_ACTOR_1:-9467}:9464"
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
    ports:
      - "127.0.0.1:${RCI_METRICS_PORT_ACTOR_2:-9468}:9464"

  # --- optional: `docker-compose --profile observability up` (images from Docker Hub) ---
  # Prometheus scrapes every service's /metrics, Promtail ships the JSON logs to Loki, and
  # Grafana shows both (dashboards in deploy/observability/grafana). Not run by the tests:
  # the build machines have no image registry, and none of these is a Debian package that
  # could be copied into a bare image (Prometheus is, Loki, Promtail and Grafana are not).
  prometheus:
    image: prom/prometheus:v2.53.0
    profiles: ["observability"]
    volumes:
      - ./observability/prometheus.yml:/etc/prometheus/prometheus.yml:ro
    ports:
      - "127.0.0.1:9090:9090"

  loki:
    image: grafana/loki:3.1.0
    profiles: ["observability"]
    command: ["-config.file=/etc/loki/local-config.yaml"]

  promtail:
    image: grafana/promtail:3.1.0
    profiles: ["observability"]
    command: ["-config.file=/etc/promtail/promtail.yml"]
    volumes:
      - ./observability/promtail.yml:/etc/promtail/promtail.yml:ro
      - /var/run/docker.sock:/var/run/docker.sock:ro

  grafana:
    image: grafana/grafana:11.1.0
    profiles: ["observability"]
    environment:
      GF_AUTH_ANONYMOUS_ENABLED: "true"
      GF_AUTH_ANONYMOUS_ORG_ROLE: Viewer
    volumes:
      - ./observability/grafana/provisioning:/etc/grafana/provisioning:ro
      - ./observability/grafana/dashboards:/var/lib/grafana/dashboards:ro
    ports:
      - "127.0.0.1:3000:3000"

volumes:
  iceoryx2:
  jobs:
  spool:
  learner:
