# The two commands a newcomer needs: `make run` (the main job on the embedded default) and
# `make test`. Both run the idempotent setup first (libtorch + test references, once).
CARGO ?= cargo
RUN_ARGS ?=

.PHONY: setup run test bench lint parity

setup:
	@bash scripts/setup.sh

run: setup
	$(CARGO) run --release -p rci -- run $(RUN_ARGS)

test: setup
	$(CARGO) test --workspace --all-targets
	$(CARGO) test --workspace --doc

bench: setup
	$(CARGO) run --release -p rci -- bench

lint: setup
	$(CARGO) fmt --all -- --check
	$(CARGO) clippy --workspace --all-targets -- -D warnings

parity: setup
	bash tests/parity/run.sh
