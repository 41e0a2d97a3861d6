#!/usr/bin/env bash
# `make test-aarch64`: cross-builds the crate and its tests for aarch64-unknown-linux-gnu
# (Raspberry Pi 4/5, Jetson) with Debian's g++-aarch64-linux-gnu against the aarch64
# libtorch, and runs a subset under qemu-user.
#
# What runs: the library's unit tests (kinematics, codec, driver, store, camera, eval,
# simulator, SPNPB, CLIP) and the codec's tests (tests/hardware/mycobot_codec.rs, the
# `mycobot_codec::` tests of the `hardware` test binary); under qemu without the few SPNPB tests
# that take minutes there (GAZE_AARCH64_SKIP below). qemu-user must be 8 or newer: Debian 12's
# own 7.2 runs libtorch's aarch64 build into SIGSEGV at its first tensor operation, so
# scripts/install-debian-deps.sh installs 10.0 from bookworm-backports. With an older qemu
# the SPNPB and CLIP tests are built but skipped, and the script says so.
#
# Environment: LIBTORCH_AARCH64 (default: <repo>/.libtorch/libtorch-aarch64),
#              GAZE_AARCH64_TESTS (cargo test targets, default "--lib"; the codec's tests
#              run after them),
#              GAZE_AARCH64_SKIP (test name filters skipped under qemu; default: the slow
#              tests below).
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
# The emulated CPU: a Raspberry Pi 4's Cortex-A72 (Armv8.0, NEON, no SVE) unless QEMU_CPU says
# otherwise, so the tests run on the smallest instruction set gaze is built for.
[[ $native == 0 ]] && export QEMU_CPU=${QEMU_CPU:-cortex-a72}

read -r -a tests <<<"${GAZE_AARCH64_TESTS:---lib}"
# Under qemu every libtorch kernel is emulated instruction by instruction: these five run
# hundreds of PB updates or lane passes and take 2-20 minutes each there (3 s natively);
# they run natively on an aarch64 machine.
slow="spnpb::pb::tests::p_stays_within_the_bound spnpb::pb::tests::lanes_agree_with_one_lane"
slow+=" spnpb::pb::tests::bf16_update_steps_like_the_f32_update spnpb::fast::tests::fused_lanes_are_close_to_the_reference"
slow+=" spnpb::pb::tests::the_acceptance_rule_compares_fp32_losses_on_every_backend"
skip=()
if [[ $native == 0 ]]; then
  default_skip=$slow
  major=$(qemu-aarch64 --version | sed -n 's/^qemu-aarch64 version \([0-9]*\).*/\1/p')
  if [[ -z $major || $major -lt 8 ]]; then
    echo "warning: qemu-aarch64 ${major:-of unknown version} runs libtorch into SIGSEGV (8 or newer needed:" \
      "scripts/install-debian-deps.sh cross installs it); the SPNPB and CLIP tests are built but SKIPPED" >&2
    default_skip="spnpb vlm"
  fi
  for f in ${GAZE_AARCH64_SKIP-$default_skip}; do skip+=(--skip "$f"); done
  echo "test-aarch64: under $(qemu-aarch64 --version | head -1); skipped: ${GAZE_AARCH64_SKIP-$default_skip}"
fi
start=$(date +%s)
cargo build --profile cross --target "$target" --lib --bins
# Every test target builds (and links against the aarch64 libtorch); the subset runs.
cargo test --profile cross --target "$target" --no-run --lib --test model --test hardware
built=$(date +%s)
status=0
cargo test --profile cross --target "$target" --no-fail-fast "${tests[@]}" -- "${skip[@]}" || status=$?
cargo test --profile cross --target "$target" --test hardware -- mycobot_codec:: "${skip[@]}" || status=$?
end=$(date +%s)
echo "test-aarch64: build $((built - start)) s, tests under qemu $((end - built)) s;" \
  "target/$target: $(du -sh "target/$target" | cut -f1)"
exit "$status"
