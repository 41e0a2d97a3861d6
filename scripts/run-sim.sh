#!/usr/bin/env bash
# What `make run` does until the daemon lands: shows the simulator by rendering the
# camera's view toward each object of the basic scene.
set -euo pipefail
cd "$(dirname "$0")/.."
mkdir -p reports/sim
bin=target/release/gaze
for j in "-140,-30,-20,-10" "-70,-30,-20,-10" "0,-30,-20,-10" "70,-30,-20,-10" "140,-30,-20,-10"; do
  "$bin" sim render --scene basic --env E0 --joints="$j" -o "reports/sim/view_${j//,/_}.png"
done
echo "views written to reports/sim/"
