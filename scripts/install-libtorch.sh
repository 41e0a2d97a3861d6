#!/usr/bin/env bash
# Installs a CPU libtorch 2.13.0 (what tch/torch-sys 0.26.0 expect) into .libtorch/libtorch,
# carved out of PyPI wheels, because download.pytorch.org is not reachable from the
# machines this project is built on.
#
# - for the machine it runs on (x86_64 or aarch64: a Raspberry Pi 4/5, a Jetson), or for a
#   cross target named by the first argument or GAZE_LIBTORCH_ARCH (`aarch64`, `x86_64`,
#   or a Rust target triple such as `aarch64-unknown-linux-gnu`); a cross install goes to
#   .libtorch/libtorch-<arch> unless GAZE_LIBTORCH_DIR says otherwise;
# - idempotent: a complete install is detected by its stamp file and left alone;
# - hash-pinned: every wheel is checked against the sha256 below before it is opened;
# - atomic: the tree is assembled in a temporary folder and renamed into place last, so an
#   interrupted run never leaves a tree that looks complete.
#
# Environment: GAZE_LIBTORCH_ARCH (default: the first argument, else `uname -m`),
#              GAZE_LIBTORCH_DIR  (default: <repo>/.libtorch/libtorch for the host's arch,
#                                  <repo>/.libtorch/libtorch-<arch> for another),
#              GAZE_WHEEL_CACHE   (default: ~/.cache/gaze/wheels).
set -euo pipefail

VERSION=2.13.0
repo=$(cd "$(dirname "$0")/.." && pwd)
host=$(uname -m)
arch=${1:-${GAZE_LIBTORCH_ARCH:-$host}}
arch=${arch%%-*}   # aarch64-unknown-linux-gnu -> aarch64
case "$arch" in
  x86_64|amd64) arch=x86_64 ;;
  aarch64|arm64) arch=aarch64 ;;
  *) echo "error: no libtorch for architecture '$arch' (x86_64 and aarch64 are supported)" >&2; exit 1 ;;
esac
if [[ $arch == "$host" ]]; then
  dest=${GAZE_LIBTORCH_DIR:-$repo/.libtorch/libtorch}
else
  dest=${GAZE_LIBTORCH_DIR:-$repo/.libtorch/libtorch-$arch}
fi
cache=${GAZE_WHEEL_CACHE:-${XDG_CACHE_HOME:-$HOME/.cache}/gaze/wheels}
stamp="$dest/.gaze-complete"

# An install made before the arch was recorded is an x86_64 one.
if [[ -f "$stamp" && "$(cat "$dest/build-version" 2>/dev/null)" == "$VERSION" &&
      "$(cat "$dest/.gaze-arch" 2>/dev/null || echo x86_64)" == "$arch" ]]; then
  echo "libtorch $VERSION ($arch) already installed at $dest"
  exit 0
fi

# name | version | wheel file | sha256. The torch wheel's libtorch_cpu.so links the CUDA
# runtime and CUPTI (it never initializes them on a CPU-only run), so those two small
# libraries come from NVIDIA's wheels; libtorch_cuda.so (~470 MB) is left out.
case "$arch" in
  x86_64)
    platforms=(manylinux_2_28_x86_64 manylinux_2_25_x86_64 manylinux_2_17_x86_64 manylinux2014_x86_64)
    wheels=(
      "torch|2.13.0|torch-2.13.0-cp311-cp311-manylinux_2_28_x86_64.whl|60fcdcb2f3876e21146cb4524ef06397d727ca9ad5f020818547e25075fe3cb7"
      "nvidia-cuda-runtime|13.0.96|nvidia_cuda_runtime-13.0.96-py3-none-manylinux2014_x86_64.manylinux_2_17_x86_64.whl|7f82250d7782aa23b6cfe765ecc7db554bd3c2870c43f3d1821f1d18aebf0548"
      "nvidia-cuda-cupti|13.0.85|nvidia_cuda_cupti-13.0.85-py3-none-manylinux_2_25_x86_64.whl|4eb01c08e859bf924d222250d2e8f8b8ff6d3db4721288cf35d14252a4d933c8"
    )
    # The libraries of torch/lib that libtorch_cpu.so needs (its BLAS is linked in).
    libs="libtorch_cpu.so libc10.so libgomp.so.1"
    ;;
  aarch64)
    platforms=(manylinux_2_28_aarch64 manylinux_2_25_aarch64 manylinux_2_17_aarch64 manylinux2014_aarch64)
    wheels=(
      "torch|2.13.0|torch-2.13.0-cp311-cp311-manylinux_2_28_aarch64.whl|092790c696a760c729fd5722835f50b9d81fd7c8f141571f3f3cf4081a8f664c"
      "nvidia-cuda-runtime|13.0.96|nvidia_cuda_runtime-13.0.96-py3-none-manylinux2014_aarch64.manylinux_2_17_aarch64.whl|ef9bcbe90493a2b9d810e43d249adb3d02e98dd30200d86607d8d02687c43f55"
      "nvidia-cuda-cupti|13.0.85|nvidia_cuda_cupti-13.0.85-py3-none-manylinux_2_25_aarch64.whl|796bd679890ee55fb14a94629b698b6db54bcfd833d391d5e94017dd9d7d3151"
    )
    # On aarch64 the BLAS/LAPACK (NVPL) and the Arm Compute Library are separate files.
    libs="libtorch_cpu.so libc10.so libgomp.so.1 libarm_compute.so libarm_compute_graph.so
          libnvpl_blas_lp64_gomp.so.0 libnvpl_blas_core.so.0 libnvpl_lapack_lp64_gomp.so.0 libnvpl_lapack_core.so.0"
    ;;
esac

# The empty stand-in for libtorch.so (below) is built by a C compiler for the target.
if [[ $arch == "$host" ]]; then
  cc=${CC:-gcc}
else
  cc=${GAZE_TARGET_CC:-$arch-linux-gnu-gcc}
fi
command -v "$cc" >/dev/null || {
  echo "error: the C compiler '$cc' for $arch is missing (Debian: apt-get install gcc-${arch//_/-}-linux-gnu, or run scripts/install-debian-deps.sh)" >&2
  exit 1
}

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
    "${platforms[@]/#/--platform=}" \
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

echo "extracting libtorch ($arch) into $dest ..."
"$python" - "$cache" "$work" "$libs" "${wheels[0]}" "${wheels[1]}" "${wheels[2]}" <<'PY'
import os, shutil, sys, zipfile
cache, work, libs = sys.argv[1], sys.argv[2], sys.argv[3].split()
files = [e.split("|")[2] for e in sys.argv[4:]]
lib = os.path.join(work, "lib"); os.makedirs(lib)

def extract(zf, member, target):
    os.makedirs(os.path.dirname(target), exist_ok=True)
    with zf.open(member) as src, open(target, "wb") as dst:
        shutil.copyfileobj(src, dst, 1 << 20)

with zipfile.ZipFile(os.path.join(cache, files[0])) as zf:
    wanted = {"torch/lib/" + name for name in libs}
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
echo "" | "$cc" -x c -shared -fPIC -o "$work/lib/libtorch.so" -
chmod 0755 "$work"/lib/*.so*
echo "$VERSION" > "$work/build-version"
echo "$arch" > "$work/.gaze-arch"
date -u +%FT%TZ > "$work/.gaze-complete"

rm -rf "$dest.old"
[[ -e "$dest" ]] && mv "$dest" "$dest.old"
mv "$work" "$dest"
trap - EXIT
rm -rf "$dest.old"
echo "libtorch $VERSION ($arch) installed at $dest ($(du -sh "$dest" | cut -f1))"
