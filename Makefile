# The two commands a newcomer needs: `make run` (the main job on the embedded default) and
# `make test`. Both run the idempotent setup first (libtorch + test references, once).
CARGO ?= cargo
RUN_ARGS ?=

.PHONY: setup run test bench lint parity image cluster-up cluster-down fuzz fuzz-smoke osrl-agreement profile-check dashboards-check soak

image: setup
	bash deploy/build-image.sh

# LEARNERS=N: N learner replicas (`make cluster-up LEARNERS=2`)
LEARNERS ?= 1
cluster-up: setup
	LEARNERS=$(LEARNERS) bash deploy/cluster.sh up

cluster-down:
	bash deploy/cluster.sh down

setup:
	@bash scripts/setup.sh

run: setup
	$(CARGO) run --release -p rci -- run $(RUN_ARGS)

test: setup
	@if docker info >/dev/null 2>&1; then RCI_IMAGE_PROFILE=dev bash deploy/build-image.sh; \
	else echo "no Docker engine answers: the compose cluster test will be skipped"; fi
	$(CARGO) test --workspace --all-targets
	$(CARGO) test --workspace --doc

bench: setup
	$(CARGO) run --release -p rci -- bench

# fmt, clippy, the architecture test (forbidden edges, `unsafe` only where ARCHITECTURE.md
# says, module docs), unused dependencies (machete) and licenses/bans/sources (deny.toml).
# The architecture test runs with --workspace: the features `make test` builds with, so that
# build reuses its crates instead of compiling tch and every rci crate a second time.
lint: setup
	$(CARGO) fmt --all -- --check
	$(CARGO) clippy --workspace --all-targets -- -D warnings
	$(CARGO) test --workspace --test architecture
	@tools=$$(bash scripts/lint-tools.sh) && \
	PATH="$$tools:$$PATH" $(CARGO) machete && \
	PATH="$$tools:$$PATH" $(CARGO) deny --log-level error check licenses bans sources

parity: setup
	bash tests/parity/run.sh

# The same small pipeline from a dev and a release build, compared byte for byte stage by
# stage (tests/profiles/run.sh; exit 1 and the first differing stage when they differ).
profile-check: setup
	bash tests/profiles/run.sh

# This project's BCQ-L against OSRL's own BCQL (osrl-lib) on one mixed Highway dataset, every
# policy evaluated on the same episodes (tests/osrl/agreement.py; exit 1 when they differ by
# more than 2 SE). AGREE_ARGS, e.g. "--seeds 8 --methods vanilla,sparse" or "--small".
AGREE_WORK ?= /tmp/rci-osrl-agreement
AGREE_ARGS ?= --seeds 5 --methods vanilla,sparse
osrl-agreement: setup
	$(CARGO) build --release -p rci
	"$${RCI_CACHE:-$${XDG_CACHE_HOME:-$$HOME/.cache}/rci}/venv-py/bin/python" tests/osrl/agreement.py \
		--rci "$${CARGO_TARGET_DIR:-target}/release/rci" --work $(AGREE_WORK) $(AGREE_ARGS)

# The Grafana dashboards against a real Prometheus (Debian's, installed when missing) and
# the services' real JSON logs, on the compose cluster (tests/observability/check_dashboards.py).
dashboards-check: setup
	@command -v prometheus >/dev/null || { \
		SUDO=$$([ "$$(id -u)" = 0 ] || echo sudo); \
		DEBIAN_FRONTEND=noninteractive $$SUDO apt-get install -y --no-install-recommends prometheus \
		|| { $$SUDO apt-get update && DEBIAN_FRONTEND=noninteractive $$SUDO apt-get install -y --no-install-recommends prometheus; }; }
	RCI_IMAGE_PROFILE=dev bash deploy/build-image.sh
	$(CARGO) build -p rci
	python3 tests/observability/check_dashboards.py

# The chaos soak against the compose cluster (tests/e2e/tests/compose.rs): SOAK_JOBS mixed
# jobs from SOAK_CLIENTS clients over SOAK_SECONDS while a random service process is killed
# every 20-40 s; then every job's outcome, the spool, /dev/shm and each service's memory.
SOAK_SECONDS ?= 600
SOAK_JOBS ?= 20
SOAK_CLIENTS ?= 5
soak: setup
	RCI_IMAGE_PROFILE=dev bash deploy/build-image.sh
	RCI_SOAK_SECONDS=$(SOAK_SECONDS) RCI_SOAK_JOBS=$(SOAK_JOBS) RCI_SOAK_CLIENTS=$(SOAK_CLIENTS) \
		$(CARGO) test -p rci-e2e --test compose -- --ignored --nocapture compose_cluster_soak_loses_nothing

# Coverage-guided fuzzing of every parser of untrusted input (cargo-fuzz on nightly; says so
# and stops without one). `fuzz` explores for FUZZ_SECONDS per target from a random seed;
# `fuzz-smoke`, what CI runs, tries FUZZ_RUNS inputs per target from seed 1, the same
# inputs on every machine, so its verdict repeats.
FUZZ_SECONDS ?= 60
FUZZ_RUNS ?= 300000
fuzz:
	bash scripts/fuzz.sh $(FUZZ_SECONDS)

fuzz-smoke:
	FUZZ_RUNS=$(FUZZ_RUNS) bash scripts/fuzz.sh
