#!/usr/bin/env bash
# The peer of `gaze bench --peer`: a Python with PyTorch 2.13 (the wheel that
# scripts/install-libtorch.sh caches, so the same libtorch as gaze's) for
# scripts/bench-peer.py. Prints the Python's path on its last line.
#
# The x86_64 wheel's Python module links the CUDA libraries; a CPU-only machine has none,
# so empty stand-ins are made for those the module names (bench-peer.py loads torch with
# lazy binding, and nothing on the CPU path calls into them). The two that the wheel's
# symbols are versioned against come from the libtorch install (.libtorch/libtorch/lib).
#
# Environment: GAZE_PEER_VENV (default ~/.cache/gaze/peer-venv), GAZE_WHEEL_CACHE (as
# install-libtorch.sh). Idempotent: a complete environment is left alone.
set -euo pipefail

repo=$(cd "$(dirname "$0")/.." && pwd)
venv=${GAZE_PEER_VENV:-${XDG_CACHE_HOME:-$HOME/.cache}/gaze/peer-venv}
cache=${GAZE_WHEEL_CACHE:-${XDG_CACHE_HOME:-$HOME/.cache}/gaze/wheels}
arch=$(uname -m)
stubs="$venv/cuda-stubs"

if [[ -f "$venv/.gaze-complete" ]]; then
  echo "$venv/bin/python-peer"
  exit 0
fi
bash "$repo/scripts/install-libtorch.sh" >&2
wheel=$(ls "$cache"/torch-2.13.0-cp311-cp311-manylinux_2_28_"$arch".whl 2>/dev/null | head -1)
[[ -n "$wheel" ]] || { echo "error: no cached torch wheel for $arch in $cache (scripts/install-libtorch.sh makes it)" >&2; exit 1; }
py=$(command -v python3.11 || true)
[[ -n "$py" ]] || { echo "error: the torch wheel is for CPython 3.11; no python3.11 here" >&2; exit 1; }

rm -rf "$venv"
"$py" -m venv "$venv"
"$venv/bin/pip" install -q --no-deps "$wheel" >&2
"$venv/bin/pip" install -q numpy typing_extensions sympy networkx jinja2 filelock fsspec >&2

mkdir -p "$stubs"
lib="$venv/lib/python3.11/site-packages/torch/lib"
if [[ $arch == x86_64 ]]; then
  missing=$(ldd "$lib/libtorch_python.so" "$lib/libtorch_cuda.so" 2>/dev/null | awk '/not found/ {print $1}' | sort -u)
  : > "$stubs/empty.c"
  for so in $missing; do
    if [[ -f "$repo/.libtorch/libtorch/lib/$so" ]]; then
      cp "$repo/.libtorch/libtorch/lib/$so" "$stubs/"
    else
      gcc -shared -fPIC -o "$stubs/$so" "$stubs/empty.c" -Wl,-soname,"$so"
    fi
  done
fi
cat > "$venv/bin/python-peer" <<WRAP
#!/usr/bin/env bash
LD_LIBRARY_PATH="$stubs\${LD_LIBRARY_PATH:+:\$LD_LIBRARY_PATH}" exec "$venv/bin/python" "\$@"
WRAP
chmod +x "$venv/bin/python-peer"
"$venv/bin/python-peer" -c 'import os, sys; sys.setdlopenflags(os.RTLD_LAZY | os.RTLD_GLOBAL); import torch; print("torch", torch.__version__)' >&2
touch "$venv/.gaze-complete"
echo "$venv/bin/python-peer"
