#!/usr/bin/env bash
# Creates (once) a Python 3.11 virtual environment with Home Assistant core 2024.3.3 and the
# requirements of the integrations that tests/integrations/home_assistant_real.rs sets up
# (MQTT, webhook, automation, image, camera, the frontend, the recorder and what they depend
# on; about 700 MB, 3–4 minutes with a fast link), so that the test can
# run `hass -c DIR --skip-pip` without reaching PyPI at run time. Idempotent: does nothing
# when the environment is there already.
#   scripts/ha-venv.sh [DIR]   (default: ~/.cache/gaze/ha-2024.3.3, kept across runs;
#                               the test looks there too, or where GAZE_HA_VENV says)
# Needs python3.11 (the release line HA 2024.3 supports) with the venv module, and PyPI.
set -euo pipefail
cd "$(dirname "$0")/.."
want=2024.3.3
dir=${1:-${GAZE_HA_VENV:-${XDG_CACHE_HOME:-$HOME/.cache}/gaze/ha-$want}}
py="$dir/bin/python"
if [[ -x $py && -f $dir/.complete ]] &&
  "$py" -c "import homeassistant.const as c, sys; sys.exit(c.__version__ != '$want')" 2>/dev/null; then
  exit 0
fi
python=${PYTHON311:-python3.11}
if ! "$python" -c "import venv, ensurepip, sys; assert sys.version_info[:2] == (3, 11)" 2>/dev/null; then
  echo "error: $python is not a Python 3.11 that can create virtual environments" >&2
  exit 1
fi
mkdir -p "$(dirname "$dir")"
# What an interrupted run left (a venv without .complete) is made again; anything else there
# is not ours to remove.
if [[ -e $dir && ! -f $dir/pyvenv.cfg && -n $(ls -A "$dir") ]]; then
  echo "error: $dir exists and is not a Python environment; remove it or name another DIR" >&2
  exit 1
fi
rm -rf "$dir"
"$python" -m venv "$dir"
pip=("$dir/bin/python" -m pip install --quiet --disable-pip-version-check --prefer-binary)
# Home Assistant pins the versions it was released with in its package_constraints.txt:
# without them pip takes the newest of every loose dependency, some of which no longer
# ship wheels for Python 3.11. Read it from the wheel first, then install under it.
"$dir/bin/python" -m pip download --quiet --disable-pip-version-check --no-deps -d "$dir/wheel" "homeassistant==$want"
"$dir/bin/python" - "$dir/wheel" "$dir/constraints.txt" <<'PY'
import pathlib, sys, zipfile
wheel = next(pathlib.Path(sys.argv[1]).glob("homeassistant-*.whl"))
text = zipfile.ZipFile(wheel).read("homeassistant/package_constraints.txt").decode()
pathlib.Path(sys.argv[2]).write_text(text)
PY
# josepy 2 dropped what HA 2024.3's acme dependency imports.
"${pip[@]}" -c "$dir/constraints.txt" "$dir"/wheel/homeassistant-*.whl "josepy<2"
# `--skip-pip` makes HA import the integrations' requirements without installing them: install
# them here, at the versions HA 2024.3.3 pins in the integrations' manifests, under the
# constraints of its package_constraints.txt. The list: the integrations that the test's
# configuration.yaml and the MQTT config entry set up (the frontend among them: without it
# Home Assistant starts in recovery mode) and the recorder, with their dependencies.
"$dir/bin/python" - "$dir/requirements.txt" <<'PY'
import json, pathlib, sys
import homeassistant.components as comps
root = pathlib.Path(comps.__file__).parent
todo = ["mqtt", "recorder", "image", "camera", "webhook", "automation", "api", "config",
        "onboarding", "http", "websocket_api", "person", "hardware", "network", "logger",
        "system_log", "frontend", "backup", "notify", "input_boolean"]
seen, reqs = set(), []
while todo:
    name = todo.pop()
    if name in seen:
        continue
    seen.add(name)
    manifest = json.loads((root / name / "manifest.json").read_text())
    reqs += manifest.get("requirements", [])
    todo += manifest.get("dependencies", [])
# `hass --script check_config` would install its own at run time.
import ast
script = (root.parent / "scripts" / "check_config.py").read_text()
reqs += next(ast.literal_eval(n.value) for n in ast.parse(script).body
             if isinstance(n, ast.Assign) and getattr(n.targets[0], "id", "") == "REQUIREMENTS")
pathlib.Path(sys.argv[1]).write_text("".join(sorted(set(f"{r}\n" for r in reqs))))
PY
"${pip[@]}" -r "$dir/requirements.txt" -c "$dir/constraints.txt"
rm -rf "$dir/wheel"
"$dir/bin/python" -c "import paho.mqtt, sqlalchemy, fnv_hash_fast, psutil_home_assistant, PIL, turbojpeg, colorlog"
touch "$dir/.complete"
echo "Home Assistant $want installed in $dir"
