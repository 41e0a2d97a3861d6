#!/usr/bin/env bash
# `make test-aarch64`: cross-builds the crate and its tests for aarch64-unknown-linux-gnu
# (Raspberry Pi 4/5, Jetson) with Debian's g++-aarch64-linux-gnu against the aarch64
# libtorch, and runs a subset under qemu-user.
#
# What runs: the library's unit tests except those that call libtorch (kinematics, codec,
# driver, store, camera, eval, simulator: 61 of 96), and tests/mycobot_codec.rs. What is
# only built: the SPNPB and CLIP tests (`spnpb::`, `vlm::`, tests/spnpb_core.rs): under
# Debian 12's qemu-user 7.2 libtorch dies with SIGSEGV at its first operation (its CPU
# detection has read the x86 host's /proc/cpuinfo and sysfs, which qemu 7.2 passes through),
# so they run on a real aarch64 machine only (`make test-aarch64` there runs them natively).
#
# Environment: LIBTORCH_AARCH64 (default: <repo>/.libtorch/libtorch-aarch64),
#              GAZE_AARCH64_TESTS (cargo test targets, default "--lib --test mycobot_codec"),
#              GAZE_AARCH64_SKIP (test name filters skipped under qemu, default "spnpb vlm").
set -euo pipefail
cd "$(dirname "$0")/.."
target=aarch64-unknown-linux-gnu
sysroot=/usr/aarch64-linux-gnu

# On an aarch64 machine (a Pi, a Jetson) the same subset runs natively.
native=0
[[ $(uname -m) == aarch64 ]] && native=1
if [[ $native == 0 ]]; then
  for tool in aarch64-linux-gnu-gcc aarch64-linux-gnu-g++ qemu-aarch64; do
    command -v "$tool" >/dev/null || {
      echo "error: $tool is missing (Debian: g++-aarch64-linux-gnu, qemu-user; run 'scripts/install-debian-deps.sh cross' as root)" >&2
      exit 1
    }
  done
fi
if ! rustup target list --installed 2>/dev/null | grep -qx "$target"; then
  echo "adding the Rust target $target ..."
  rustup target add "$target" || {
    echo "error: 'rustup target add $target' failed: the aarch64 standard library could not be installed (network? a toolchain not managed by rustup?)" >&2
    exit 1
  }
fi

if [[ $native == 1 ]]; then
  libtorch=${LIBTORCH_AARCH64:-$PWD/.libtorch/libtorch}
else
  libtorch=${LIBTORCH_AARCH64:-$PWD/.libtorch/libtorch-aarch64}
fi
GAZE_LIBTORCH_DIR=$libtorch bash scripts/install-libtorch.sh aarch64

export LIBTORCH=$libtorch
if [[ $native == 0 ]]; then
export CARGO_TARGET_AARCH64_UNKNOWN_LINUX_GNU_LINKER=aarch64-linux-gnu-gcc
export CC_aarch64_unknown_linux_gnu=aarch64-linux-gnu-gcc
export CXX_aarch64_unknown_linux_gnu=aarch64-linux-gnu-g++
export AR_aarch64_unknown_linux_gnu=aarch64-linux-gnu-ar
export CARGO_TARGET_AARCH64_UNKNOWN_LINUX_GNU_RUNNER="qemu-aarch64 -L $sysroot"
export QEMU_LD_PREFIX=$sysroot
fi
# Under emulation every thread is slow; one torch thread, as the unit tests assume.
export OMP_NUM_THREADS=1

read -r -a tests <<<"${GAZE_AARCH64_TESTS:---lib --test mycobot_codec}"
skip=()
if [[ $native == 0 ]]; then
  for f in ${GAZE_AARCH64_SKIP-spnpb vlm}; do skip+=(--skip "$f"); done
fi
start=$(date +%s)
cargo build --profile cross --target "$target" --lib --bins
# Every test target builds (and links against the aarch64 libtorch); the subset runs.
cargo test --profile cross --target "$target" --no-run --lib --test spnpb_core --test mycobot_codec
built=$(date +%s)
cargo test --profile cross --target "$target" --no-fail-fast "${tests[@]}" -- "${skip[@]}"
end=$(date +%s)
echo "test-aarch64: build $((built - start)) s, tests under qemu $((end - built)) s;" \
  "target/$target: $(du -sh "target/$target" | cut -f1)"
