# The two set-up commands of a fresh machine (see README):
#   make run   - installs what is missing, then runs gaze on the simulator
#   make test  - installs what is missing, then runs the whole test suite
.PHONY: run test test-aarch64 deps test-deps libtorch debian-deps lint bench install

CARGO ?= cargo

deps: libtorch debian-deps

libtorch:
	bash scripts/install-libtorch.sh

debian-deps:
	bash scripts/install-debian-deps.sh

run: deps
	$(CARGO) build --release
	bash scripts/run-sim.sh

# The Python environment with pymycobot for tests/hardware/mycobot_pymycobot.rs. Without network
# the test says SKIPPED (and fails on CI, where it must run). Home Assistant core 2024.3.3 for
# tests/integrations/home_assistant_real.rs (cached in ~/.cache/gaze; the test fails without it).
test-deps: debian-deps
	bash scripts/pymycobot-venv.sh || echo "warning: no pymycobot environment; tests/hardware/mycobot_pymycobot.rs will be skipped" >&2
	bash scripts/ha-venv.sh || echo "warning: no Home Assistant environment; tests/integrations/home_assistant_real.rs will fail" >&2

# The whole suite (scripts/test.sh): every test target built, then two lanes at once: the
# binaries that compute (unit tests, tests/daemon) and those that mostly wait (tests/api,
# tests/integrations, tests/hardware, on more test threads), followed by tests/model.
test: deps test-deps
	CARGO="$(CARGO)" bash scripts/test.sh

# Cross-builds for aarch64 (Raspberry Pi 4/5, Jetson) and runs the library's unit tests
# and the SPNPB and codec tests under qemu-user (scripts/test-aarch64.sh).
test-aarch64:
	bash scripts/install-debian-deps.sh cross
	bash scripts/test-aarch64.sh

# Puts `gaze` on the PATH (~/.cargo/bin). It finds libtorch in this checkout's .libtorch/
# (its run path), so keep the checkout where it is.
install: deps
	$(CARGO) install --path . --locked

# The layering rule of docs/ARCHITECTURE.md ("Layers"): no cycle among the top-level
# modules of src/, no edge up the layers; the self-test shows it failing on a back edge.
# The second clippy run builds the Docker image's feature set (`v4l`, which needs libclang).
lint: deps
	bash scripts/install-debian-deps.sh lint
	$(CARGO) fmt --all -- --check
	$(CARGO) clippy --all-targets -- -D warnings
	$(CARGO) clippy --features v4l --all-targets -- -D warnings
	bash scripts/lint-dockerfile.sh
	python3 scripts/check-layers.py --self-test
	python3 scripts/check-layers.py
	python3 scripts/check-doc-links.py

bench: deps
	$(CARGO) bench
