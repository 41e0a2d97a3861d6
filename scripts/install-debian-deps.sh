#!/usr/bin/env bash
# Installs the Debian packages the build and the tests need, if any are missing.
# Idempotent; does nothing when everything is there. With the argument `cross` (what
# `make test-aarch64` passes), also what cross-building and emulating aarch64 needs; with
# `lint` (what `make lint` passes), also what the lints build.
set -euo pipefail
# chromium and chromium-driver: the browser tests (tests/api/browser.rs) drive a headless
# Chromium over WebDriver. Both come from the same Debian source package, so apt installs
# matching versions; a fixed version is not pinned because Debian's security archive keeps
# only the latest build of a browser.
# mosquitto: the MQTT broker that tests/integrations/mqtt.rs starts on a free loopback port (with
# mosquitto_passwd for its password test); Home Assistant's own broker is the same program.
packages=(gcc g++ make python3 python3-pip python3-venv pkg-config chromium chromium-driver mosquitto)
# `make lint`: libclang-dev, for the clippy run with `--features v4l` (the Docker image's
# feature set: the v4l crate's bindgen loads libclang).
if [[ ${1:-} == lint ]]; then
  packages+=(libclang-dev)
fi
# `make test-aarch64` on an x86_64 machine: g++-aarch64-linux-gnu (the cross compiler,
# linker and aarch64 C library) and qemu-user 8 or newer (runs its test binaries). Debian
# 12's own qemu-user 7.2 runs libtorch's aarch64 build into SIGSEGV at its first tensor
# operation; 10.0 from bookworm-backports (Debian's build of trixie's qemu for Debian 12)
# runs it, so on Debian 12 qemu-user comes from there.
qemu_major() {
  command -v qemu-aarch64 >/dev/null || return 0
  qemu-aarch64 --version 2>/dev/null | sed -n 's/^qemu-aarch64 version \([0-9]*\).*/\1/p' || true
}
backports_qemu=0
if [[ ${1:-} == cross && $(uname -m) != aarch64 ]]; then
  packages+=(g++-aarch64-linux-gnu)
  major=$(qemu_major)
  if [[ -z $major || $major -lt 8 ]]; then
    codename=$( (. /etc/os-release && echo "${VERSION_CODENAME:-}") 2>/dev/null || true)
    if [[ $codename == bookworm ]]; then
      backports_qemu=1
    else
      packages+=(qemu-user)
      if [[ -n $major ]]; then
        echo "warning: qemu-aarch64 $major runs libtorch into SIGSEGV; install qemu-user 8 or newer, or make test-aarch64 skips the SPNPB and CLIP tests" >&2
      fi
    fi
  fi
fi
missing=()
for p in "${packages[@]}"; do
  dpkg-query -W -f='${Status}' "$p" 2>/dev/null | grep -q "install ok installed" || missing+=("$p")
done
# python3 -m pip is what the libtorch installer uses, python3 -m venv what the pymycobot
# test uses (scripts/pymycobot-venv.sh); a pyenv python counts too.
if [[ ${#missing[@]} -gt 0 ]]; then
  have_py=0; python3 -m pip --version >/dev/null 2>&1 && have_py=1
  if [[ $have_py == 1 ]]; then
    filtered=()
    have_venv=0; python3 -c "import venv, ensurepip" >/dev/null 2>&1 && have_venv=1
    for p in "${missing[@]}"; do
      [[ $p == python3 || $p == python3-pip ]] && continue
      [[ $p == python3-venv && $have_venv == 1 ]] && continue
      filtered+=("$p")
    done
    missing=("${filtered[@]+"${filtered[@]}"}")
  fi
fi
if [[ ${#missing[@]} -eq 0 && $backports_qemu == 0 ]]; then
  exit 0
fi
if [[ $(id -u) -ne 0 ]]; then
  [[ ${#missing[@]} -gt 0 ]] &&
    echo "error: missing Debian packages: ${missing[*]} (run: sudo apt-get install ${missing[*]})" >&2
  [[ $backports_qemu == 1 ]] &&
    echo "error: qemu-user 8 or newer is needed (qemu-aarch64 is ${major:-missing}); on Debian 12 as root: add bookworm-backports to apt's sources and run 'apt-get install -t bookworm-backports qemu-user', or run this script as root" >&2
  exit 1
fi
if [[ $backports_qemu == 1 ]]; then
  list=/etc/apt/sources.list.d/gaze-bookworm-backports.sources
  # An enabled source only: not a commented line, not a file apt ignores.
  # (grep -q answers 0 on a match even where one of the files is missing.)
  if ! grep -qs '^[^#]*bookworm-backports' /etc/apt/sources.list /etc/apt/sources.list.d/*.list \
    /etc/apt/sources.list.d/*.sources; then
    echo "adding bookworm-backports to apt's sources ($list) for qemu-user 10"
    printf '%s\n' "Types: deb" "URIs: http://deb.debian.org/debian" "Suites: bookworm-backports" "Components: main" \
      "Signed-By: /usr/share/keyrings/debian-archive-keyring.gpg" >"$list"
  fi
fi
apt-get update -qq
if [[ ${#missing[@]} -gt 0 ]]; then
  echo "installing Debian packages: ${missing[*]}"
  DEBIAN_FRONTEND=noninteractive apt-get install -y -qq "${missing[@]}"
fi
if [[ $backports_qemu == 1 ]]; then
  echo "installing qemu-user from bookworm-backports (qemu-aarch64 is ${major:-missing}; 8 or newer runs libtorch)"
  # Without recommends: qemu-user-binfmt would register binfmt handlers, which the tests do
  # not use (they name the runner); an older qemu-user-binfmt is replaced with it.
  DEBIAN_FRONTEND=noninteractive apt-get install -y -qq --no-install-recommends -t bookworm-backports qemu-user
  major=$(qemu_major)
  if [[ -z $major || $major -lt 8 ]]; then
    echo "error: qemu-aarch64 is still ${major:-missing} after installing qemu-user from bookworm-backports" >&2
    exit 1
  fi
fi
