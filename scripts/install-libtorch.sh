#!/usr/bin/env bash
# Installs a CPU-only libtorch 2.13.0 (what tch/torch-sys 0.26.0 expect) into
# .libtorch/libtorch, carved out of PyPI wheels, because download.pytorch.org is not
# reachable from the machines this project is built on.
#
# - idempotent: a complete install is detected by its stamp file and left alone;
# - hash-pinned: every wheel is checked against the sha256 below before it is opened;
# - atomic: the tree is assembled in a temporary folder and renamed into place last, so an
#   interrupted run never leaves a tree that looks complete.
#
# Environment: GAZE_LIBTORCH_DIR (default: <repo>/.libtorch/libtorch),
#              GAZE_WHEEL_CACHE  (default: ~/.cache/gaze/wheels).
set -euo pipefail

VERSION=2.13.0
repo=$(cd "$(dirname "$0")/.." && pwd)
dest=${GAZE_LIBTORCH_DIR:-$repo/.libtorch/libtorch}
cache=${GAZE_WHEEL_CACHE:-${XDG_CACHE_HOME:-$HOME/.cache}/gaze/wheels}
stamp="$dest/.gaze-complete"

if [[ -f "$stamp" && "$(cat "$dest/build-version" 2>/dev/null)" == "$VERSION" ]]; then
  echo "libtorch $VERSION already installed at $dest"
  exit 0
fi

# name | version | wheel file | sha256
wheels=(
  "torch|2.13.0|torch-2.13.0-cp311-cp311-manylinux_2_28_x86_64.whl|60fcdcb2f3876e21146cb4524ef06397d727ca9ad5f020818547e25075fe3cb7"
  "nvidia-cuda-runtime|13.0.96|nvidia_cuda_runtime-13.0.96-py3-none-manylinux2014_x86_64.manylinux_2_17_x86_64.whl|7f82250d7782aa23b6cfe765ecc7db554bd3c2870c43f3d1821f1d18aebf0548"
  "nvidia-cuda-cupti|13.0.85|nvidia_cuda_cupti-13.0.85-py3-none-manylinux_2_25_x86_64.whl|4eb01c08e859bf924d222250d2e8f8b8ff6d3db4721288cf35d14252a4d933c8"
)

python=$(command -v python3 || true)
[[ -n "$python" ]] || { echo "error: python3 (with pip) is needed to fetch the libtorch wheels" >&2; exit 1; }

mkdir -p "$cache"
for entry in "${wheels[@]}"; do
  IFS='|' read -r name ver file sha <<<"$entry"
  path="$cache/$file"
  if [[ -f "$path" ]] && echo "$sha  $path" | sha256sum -c --quiet - 2>/dev/null; then
    continue
  fi
  rm -f "$path"
  echo "downloading $name==$ver from PyPI ..."
  tmpd=$(mktemp -d "$cache/.dl.XXXXXX")
  "$python" -m pip download --quiet --no-deps --only-binary=:all: \
    --platform manylinux_2_28_x86_64 --platform manylinux_2_25_x86_64 \
    --platform manylinux_2_17_x86_64 --platform manylinux2014_x86_64 \
    --python-version 311 --implementation cp -d "$tmpd" "$name==$ver"
  [[ -f "$tmpd/$file" ]] || { echo "error: pip did not produce $file" >&2; ls "$tmpd" >&2; exit 1; }
  if ! echo "$sha  $tmpd/$file" | sha256sum -c --quiet -; then
    echo "error: sha256 mismatch for $file; refusing to install it" >&2
    rm -rf "$tmpd"; exit 1
  fi
  mv "$tmpd/$file" "$path"
  rm -rf "$tmpd"
done

parent=$(dirname "$dest")
mkdir -p "$parent"
work=$(mktemp -d "$parent/.install.XXXXXX")
trap 'rm -rf "$work"' EXIT

echo "extracting libtorch into $dest ..."
"$python" - "$cache" "$work" "${wheels[0]}" "${wheels[1]}" "${wheels[2]}" <<'PY'
import os, shutil, sys, zipfile
cache, work = sys.argv[1], sys.argv[2]
files = [e.split("|")[2] for e in sys.argv[3:]]
lib = os.path.join(work, "lib"); os.makedirs(lib)

def extract(zf, member, target):
    os.makedirs(os.path.dirname(target), exist_ok=True)
    with zf.open(member) as src, open(target, "wb") as dst:
        shutil.copyfileobj(src, dst, 1 << 20)

with zipfile.ZipFile(os.path.join(cache, files[0])) as zf:
    wanted = {"torch/lib/libtorch_cpu.so", "torch/lib/libc10.so", "torch/lib/libgomp.so.1"}
    found = set()
    for m in zf.namelist():
        if m.startswith("torch/include/") and not m.endswith("/"):
            extract(zf, m, os.path.join(work, "include", m[len("torch/include/"):]))
        elif m in wanted:
            extract(zf, m, os.path.join(lib, os.path.basename(m)))
            found.add(m)
    missing = wanted - found
    if missing:
        sys.exit(f"torch wheel lacks {sorted(missing)}")
for f, so in ((files[1], "libcudart.so.13"), (files[2], "libcupti.so.13")):
    with zipfile.ZipFile(os.path.join(cache, f)) as zf:
        hits = [m for m in zf.namelist() if m.endswith("/" + so)]
        if not hits:
            sys.exit(f"{f} lacks {so}")
        extract(zf, hits[0], os.path.join(lib, so))
PY

# torch-sys always links -ltorch but uses none of its symbols; the wheel's libtorch.so
# would drag in the 470 MB libtorch_cuda.so, so an empty library stands in for it.
echo "" | gcc -x c -shared -fPIC -o "$work/lib/libtorch.so" -
chmod 0755 "$work"/lib/*.so*
echo "$VERSION" > "$work/build-version"
date -u +%FT%TZ > "$work/.gaze-complete"

rm -rf "$dest.old"
[[ -e "$dest" ]] && mv "$dest" "$dest.old"
mv "$work" "$dest"
trap - EXIT
rm -rf "$dest.old"
echo "libtorch $VERSION installed at $dest ($(du -sh "$dest" | cut -f1))"
