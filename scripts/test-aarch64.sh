#!/usr/bin/env bash
# `make test-aarch64`: cross-builds the tests for aarch64-unknown-linux-gnu (Raspberry Pi
# 4/5, Jetson) with Debian's g++-aarch64-linux-gnu against the aarch64 libtorch, and runs a
# subset under qemu-user: the library's unit tests (kinematics among them) and the SPNPB and
# MyCobot codec integration tests. The daemon, API, simulator and CLIP tests are left to
# the native run: under emulation they would add about an hour to CI.
#
# Environment: LIBTORCH_AARCH64 (default: <repo>/.libtorch/libtorch-aarch64),
#              GAZE_AARCH64_TESTS (default: "--lib --test spnpb_core --test mycobot_codec").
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

read -r -a tests <<<"${GAZE_AARCH64_TESTS:---lib --test spnpb_core --test mycobot_codec}"
start=$(date +%s)
cargo build --profile cross --target "$target" --lib --bins
cargo test --profile cross --target "$target" --no-run "${tests[@]}"
built=$(date +%s)
cargo test --profile cross --target "$target" --no-fail-fast "${tests[@]}"
end=$(date +%s)
echo "test-aarch64: build $((built - start)) s, tests under qemu $((end - built)) s;" \
  "target/$target: $(du -sh "target/$target" | cut -f1)"
