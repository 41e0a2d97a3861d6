#!/usr/bin/env bash
# What `make run` does: starts the daemon on the simulator (config/default.toml).
# On a first start it records trials in a simulated copy of the room and trains a model
# (about half a minute), then serves http://127.0.0.1:8080.
set -euo pipefail
cd "$(dirname "$0")/.."
exec target/release/gaze serve "$@"
