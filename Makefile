# The two set-up commands of a fresh machine (see README):
#   make run   - installs what is missing, then runs gaze on the simulator
#   make test  - installs what is missing, then runs the whole test suite
.PHONY: run test deps libtorch debian-deps lint bench

CARGO ?= cargo

deps: libtorch debian-deps

libtorch:
	bash scripts/install-libtorch.sh

debian-deps:
	bash scripts/install-debian-deps.sh

run: deps
	$(CARGO) build --release
	bash scripts/run-sim.sh

test: deps
	$(CARGO) test --no-fail-fast

lint: deps
	$(CARGO) fmt --all -- --check
	$(CARGO) clippy --all-targets -- -D warnings

bench: deps
	$(CARGO) bench
