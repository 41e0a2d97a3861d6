#!/usr/bin/env bash
# Creates (once) a Python virtual environment with pymycobot 4.0.7, the vendor's client of
# the MyCobot 280, for the test that drives `gaze emulate mycobot` with it
# (tests/hardware/mycobot_pymycobot.rs). Idempotent: does nothing when it is there already.
#   scripts/pymycobot-venv.sh [DIR]   (default: target/pymycobot-venv)
# Needs python3 with the venv module (Debian: python3-venv) and access to PyPI.
set -euo pipefail
cd "$(dirname "$0")/.."
dir=${1:-target/pymycobot-venv}
want=4.0.7
py="$dir/bin/python"
if [[ -x $py ]] && "$py" -c "import pymycobot, sys; sys.exit(pymycobot.__version__ != '$want')" 2>/dev/null; then
  exit 0
fi
if ! python3 -c "import venv, ensurepip" 2>/dev/null; then
  echo "error: python3 cannot create virtual environments (Debian: apt-get install python3-venv)" >&2
  exit 1
fi
rm -rf "$dir.tmp"
python3 -m venv "$dir.tmp"
# pymycobot and pyserial pinned: their bytes on the wire are what the test compares.
"$dir.tmp/bin/python" -m pip install --quiet --disable-pip-version-check "pymycobot==$want" "pyserial==3.5"
"$dir.tmp/bin/python" -c "import pymycobot; assert pymycobot.__version__ == '$want', pymycobot.__version__"
rm -rf "$dir"
mv "$dir.tmp" "$dir"
# The venv's scripts name the folder they were made in; a moved venv keeps working for
# `bin/python -m …`, which is all the test uses.
echo "pymycobot $want installed in $dir"
