#!/usr/bin/env bash
# The container's runtime file set, in one place. The Dockerfile's build stage runs it to
# fill /rootfs, which the slim stage copies whole; scripts/check-container.sh runs it to
# build the same tree in a temporary folder and start gaze from it.
#
#   scripts/runtime-root.sh BINARY LIBTORCH_LIB_DIR DEST
#
# DEST/usr/local/bin/gaze             the binary
# DEST/opt/libtorch/lib/              only the libraries the binary loads (ldd), from libtorch
# DEST/usr/share/gaze/config/         default.toml and the simulator's scenes
# DEST/var/lib/gaze/                  the volume: models, dataset, p, looks, state
#
# Everything else the binary loads must come with debian:bookworm-slim (the C and C++
# runtimes); anything else stops here with its name.
set -euo pipefail
bin=${1:?usage: runtime-root.sh BINARY LIBTORCH_LIB_DIR DEST}
lib=$(realpath "${2:?usage: runtime-root.sh BINARY LIBTORCH_LIB_DIR DEST}")
dest=${3:?usage: runtime-root.sh BINARY LIBTORCH_LIB_DIR DEST}
here=$(cd "$(dirname "$0")/.." && pwd)

# A hard link where the file system allows it (the check runs this often), else a copy.
put() { mkdir -p "$(dirname "$2")"; ln -f "$1" "$2" 2>/dev/null || cp -f "$1" "$2"; }

put "$(realpath "$bin")" "$dest/usr/local/bin/gaze"
chmod 0755 "$dest/usr/local/bin/gaze"
mkdir -p "$dest/opt/libtorch/lib"
deps=$(LD_LIBRARY_PATH="$lib" ldd "$bin")
if grep -q "not found" <<<"$deps"; then
  echo "runtime-root: the binary needs libraries that are nowhere: $(grep 'not found' <<<"$deps" | tr -s ' \t' ' ')" >&2
  exit 1
fi
while read -r name arrow path _; do
  [[ $arrow == "=>" ]] || continue
  real=$(realpath "$path")
  case "$real" in
    "$lib"/*) put "$real" "$dest/opt/libtorch/lib/$name" ;;
    *)
      case "$name" in
        libc.so.*|libm.so.*|libstdc++.so.*|libgcc_s.so.*|librt.so.*|libdl.so.*|libpthread.so.*|libutil.so.*) ;;
        *) echo "runtime-root: $name ($path) is neither in libtorch nor in debian:bookworm-slim" >&2; exit 1 ;;
      esac
      ;;
  esac
done <<<"$deps"
rm -rf "$dest/usr/share/gaze/config"
mkdir -p "$dest/usr/share/gaze"
cp -r "$here/config" "$dest/usr/share/gaze/config"
mkdir -p "$dest/var/lib/gaze"
