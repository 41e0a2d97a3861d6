#!/usr/bin/env bash
# Does what the container does, without a Docker engine: builds the runtime file set of
# scripts/runtime-root.sh (the Dockerfile's last stage) into a temporary root, adds the C
# runtime the slim base image provides, and runs gaze in it with chroot as the Dockerfile's
# USER, with only the Dockerfile's ENV, the way `docker run` would:
#  - without a token it must refuse to start and name GAZE_SERVER__TOKEN(_FILE);
#  - with GAZE_SERVER__TOKEN_FILE (a Docker secret) it must start on the simulator,
#    answer `gaze healthcheck` (the HEALTHCHECK), write its state into the volume and
#    nothing outside it, and stop on SIGTERM.
#
#   scripts/check-container.sh [BINARY]      (default target/debug/gaze; needs root for chroot)
set -euo pipefail
here=$(cd "$(dirname "$0")/.." && pwd)
bin=${1:-$here/target/debug/gaze}
lib=${LIBTORCH:-$here/.libtorch/libtorch}/lib
fail() { echo "check-container: FAILED: $*" >&2; exit 1; }
if [[ $(id -u) -ne 0 ]]; then
  [[ -n ${CI:-} ]] && fail "needs root (chroot)"
  echo "check-container: SKIPPED: needs root (chroot)"; exit 0
fi
[[ -x $bin ]] || fail "no binary at $bin (build it first)"

# The Dockerfile's last stage: its ENV, USER and CMD, as JSON.
stage=$(python3 - "$here/Dockerfile" <<'PY'
import json, re, sys
lines = open(sys.argv[1]).read().replace("\\\n", " ").splitlines()
last = max(i for i, l in enumerate(lines) if l.startswith("FROM "))
env, user, cmd, health = {}, None, None, None
for l in lines[last:]:
    if l.startswith("ENV "):
        k, v = l[4:].split("=", 1); env[k.strip()] = v.strip()
    elif l.startswith("USER "):
        user = l[5:].strip()
    elif l.startswith("CMD "):
        cmd = json.loads(l[4:])
    elif l.startswith("HEALTHCHECK "):
        health = json.loads(re.sub(r"^.*?CMD ", "", l))
print(json.dumps({"env": env, "user": user, "cmd": cmd, "health": health}))
PY
)
field() { python3 -c 'import json,sys; d=json.loads(sys.argv[1]); print(eval(sys.argv[2]))' "$stage" "$1"; }
user=$(field 'd["user"]')
mapfile -t envs < <(field '"\n".join(f"{k}={v}" for k, v in d["env"].items())')
mapfile -t cmd < <(field '"\n".join(d["cmd"])')
mapfile -t health < <(field '"\n".join(d["health"])')
[[ $user =~ ^[0-9]+:[0-9]+$ ]] || fail "the Dockerfile's USER ($user) is not numeric uid:gid"
[[ ${user%%:*} != 0 ]] || fail "the image runs as root"

root=$(mktemp -d /tmp/gaze-container.XXXXXX)
chmod 0755 "$root"
pid=""
cleanup() { [[ -n $pid ]] && kill -9 "$pid" 2>/dev/null; rm -rf "$root"; }
trap cleanup EXIT
bash "$here/scripts/runtime-root.sh" "$bin" "$lib" "$root"
# What debian:bookworm-slim brings: the C/C++ runtime and the dynamic loader.
while read -r path; do
  mkdir -p "$root$(dirname "$path")"; cp -L "$path" "$root$path"
done < <(LD_LIBRARY_PATH="$lib" ldd "$bin" | awk '$2 == "=>" && $3 !~ /libtorch/ {print $3} $1 ~ /^\// {print $1}')
mkdir -p "$root/tmp" "$root/run/secrets"; chmod 1777 "$root/tmp"
chown "$user" "$root/var/lib/gaze"
port=$(python3 -c 'import socket; s=socket.socket(); s.bind(("127.0.0.1", 0)); print(s.getsockname()[1])')
# `docker run -e GAZE_SERVER__BIND=…` overrides the image's ENV the same way.
image_env=("${envs[@]}" "GAZE_SERVER__BIND=0.0.0.0:$port")
in_image() { env -i "${image_env[@]}" "$@"; }
chroot_bin=$(command -v chroot)
run_as() { in_image "$chroot_bin" --userspec="$user" "$root" "$@"; }

# 1. No token: refuses, and says what to set.
set +e
out=$(run_as "${cmd[@]/#gaze//usr/local/bin/gaze}" 2>&1); rc=$?
set -e
[[ $rc -ne 0 ]] || fail "started without a token"
grep -q "GAZE_SERVER__TOKEN" <<<"$out" && grep -q "GAZE_SERVER__TOKEN_FILE" <<<"$out" \
  || fail "the refusal does not name GAZE_SERVER__TOKEN and GAZE_SERVER__TOKEN_FILE: $out"
echo "check-container: without a token: exit $rc: $(grep -o 'refusing.*' <<<"$out" | head -1)"

# 2. With a token file (a Docker secret): starts, healthy, state in the volume only.
head -c 24 /dev/urandom | od -An -tx1 | tr -d ' \n' > "$root/run/secrets/gaze_token"
chown "$user" "$root/run/secrets/gaze_token"; chmod 0400 "$root/run/secrets/gaze_token"
image_env+=("GAZE_SERVER__TOKEN_FILE=/run/secrets/gaze_token")
touch "$root/.before"
log=$(mktemp)
# `exec` all the way down (subshell → env → chroot → gaze), so that $! is gaze itself: the
# SIGTERM below, and the clean-up's kill, reach gaze, not a shell that would leave it behind.
(exec env -i "${image_env[@]}" "$chroot_bin" --userspec="$user" "$root" "${cmd[@]/#gaze//usr/local/bin/gaze}") \
  >"$log" 2>&1 &
pid=$!
ok=0
for _ in $(seq 1 120); do
  kill -0 "$pid" 2>/dev/null || { cat "$log" >&2; fail "gaze stopped at start"; }
  if hc=$(run_as "${health[@]/#gaze//usr/local/bin/gaze}" 2>&1); then ok=1; break; fi
  sleep 0.5
done
[[ $ok == 1 ]] || { tail -20 "$log" >&2; fail "the health check never passed: $hc"; }
echo "check-container: healthy: $hc"
[[ $(readlink "/proc/$pid/exe") == */usr/local/bin/gaze* ]] \
  || fail "process $pid is $(readlink "/proc/$pid/exe"), not gaze: the stop below would not reach it"
for _ in $(seq 1 60); do [[ -e $root/var/lib/gaze/models/dataset/store.json ]] && break; sleep 0.5; done
[[ -e $root/var/lib/gaze/models/dataset/store.json ]] || fail "no dataset store in the volume"
owner=$(stat -c %u:%g "$root/var/lib/gaze/models/dataset/store.json")
[[ $owner == "$user" ]] || fail "the volume's files belong to $owner, not $user"
outside=$(find "$root" -newer "$root/.before" -not -path "$root/var/lib/gaze*" -not -path "$root/tmp*" \
  -not -path "$root/run*" -not -path "$root" -print)
[[ -z $outside ]] || fail "gaze wrote outside its volume: $outside"
kill -TERM "$pid"
for _ in $(seq 1 40); do kill -0 "$pid" 2>/dev/null || break; sleep 0.5; done
kill -0 "$pid" 2>/dev/null && fail "gaze did not stop within 20 s of SIGTERM"
wait "$pid" || true
pid=""
grep -q "$(cat "$root/run/secrets/gaze_token")" "$log" && fail "the token appears in the log"
echo "check-container: passed (user $user, port $port; volume: $(find "$root/var/lib/gaze" -type f | wc -l) files)"
