#!/usr/bin/env bash
# Installs the Debian packages the build and the tests need, if any are missing.
# Idempotent; does nothing when everything is there. With the argument `cross` (what
# `make test-aarch64` passes), also what cross-building and emulating aarch64 needs.
set -euo pipefail
# chromium and chromium-driver: the browser tests (tests/api/browser.rs) drive a headless
# Chromium over WebDriver. Both come from the same Debian source package, so apt installs
# matching versions; a fixed version is not pinned because Debian's security archive keeps
# only the latest build of a browser.
# mosquitto: the MQTT broker that tests/mqtt.rs starts on a free loopback port (with
# mosquitto_passwd for its password test); Home Assistant's own broker is the same program.
packages=(gcc g++ make python3 python3-pip python3-venv pkg-config chromium chromium-driver mosquitto)
# `make test-aarch64` on an x86_64 machine: g++-aarch64-linux-gnu (the cross compiler,
# linker and aarch64 C library) and qemu-user (runs its test binaries).
if [[ ${1:-} == cross && $(uname -m) != aarch64 ]]; then
  packages+=(g++-aarch64-linux-gnu qemu-user)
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
if [[ ${#missing[@]} -eq 0 ]]; then
  exit 0
fi
if [[ $(id -u) -ne 0 ]]; then
  echo "error: missing Debian packages: ${missing[*]} (run: sudo apt-get install ${missing[*]})" >&2
  exit 1
fi
echo "installing Debian packages: ${missing[*]}"
apt-get update -qq
DEBIAN_FRONTEND=noninteractive apt-get install -y -qq "${missing[@]}"
