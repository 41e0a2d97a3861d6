#!/usr/bin/env bash
# Load and connection-flood figures of the daemon (issue 15): starts `gaze serve` on the
# simulator on a free port (no bootstrap training, a temporary model folder), runs
# examples/flood.rs against it and prints requests, statuses, latency p50/p99, the daemon's
# RSS before, during and after the flood and what became of the flood's connections.
#
#   scripts/flood.sh [flood options]    e.g. --clients 200 --idle 12000 --hold 30
#   scripts/flood.sh --mode slow-body --slow-body 512 --hold 40   issue 31's slow bodies to
#     /api/v1/hooks/slack from 2 addresses (Slack is on: a signing secret is set below)
#   scripts/flood.sh --mode ws --ws 64 --hold 45   WebSocket clients that read nothing
#   FLOOD_NOFILE=1024 scripts/flood.sh    the daemon under a lower open-file limit
#   FLOOD_BIN=/path/to/gaze scripts/flood.sh   measures another build (an older one;
#   not GAZE_…: the daemon reads every GAZE_ variable as configuration)
#
# Not a test: the figures depend on the machine. Needs `ulimit -n` above the flood's size.
set -euo pipefail
cd "$(dirname "$0")/.."
cargo build --release --example flood -q
if [[ -z ${FLOOD_BIN:-} ]]; then
  cargo build --release -q
  FLOOD_BIN=target/release/gaze
fi
ulimit -n "$(ulimit -Hn)"
# The daemon's own open-file limit (FLOOD_NOFILE=1024: a common default soft limit).
nofile=${FLOOD_NOFILE:-$(ulimit -Hn)}
port=$(python3 -c 'import socket; s=socket.socket(); s.bind(("127.0.0.1",0)); print(s.getsockname()[1])')
models=$(mktemp -d)
log=${TMPDIR:-/tmp}/gaze-flood.log
GAZE_MODEL__TRAIN_ON_START=false GAZE_MODEL__DIR="$models" RUST_LOG=${RUST_LOG:-warn} \
  GAZE_SLACK__SIGNING_SECRET=flood-signing-secret-not-a-real-one GAZE_SLACK__ALLOWED_USERS='["U1"]' \
  bash -c 'ulimit -Sn "$1"; shift; exec "$@"' _ "$nofile" "$FLOOD_BIN" serve --bind "127.0.0.1:$port" >"$log" 2>&1 &
pid=$!
trap 'kill $pid 2>/dev/null || true; wait $pid 2>/dev/null || true; rm -rf "$models"' EXIT
for _ in $(seq 100); do
  curl -fsS "http://127.0.0.1:$port/api/v1/healthz" >/dev/null 2>&1 && break
  sleep 0.2
done
# Let the camera and the arm settle into their steady state before the first figure.
sleep 3
echo "gaze: $FLOOD_BIN (pid $pid), its open-file limit $nofile"
target/release/examples/flood --addr "127.0.0.1:$port" --pid "$pid" "$@"
echo "daemon log: $log; accept errors in it: $(grep -c -i 'accept' "$log" || true), 'Too many open files': $(grep -c 'Too many open files' "$log" || true)"
