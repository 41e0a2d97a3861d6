#!/usr/bin/env bash
# Does what the container does, without a Docker engine: builds the runtime file set of
# scripts/runtime-root.sh (the Dockerfile's last stage) into a temporary root, adds the C
# runtime the slim base image provides, and runs gaze in it with chroot as the Dockerfile's
# USER (resolved the way Docker resolves it: a bare uid or name keeps the user's
# supplementary groups, `uid:gid` drops them), with only the Dockerfile's ENV, the way
# `docker run` would:
#  - without a token it must refuse to start and name GAZE_SERVER__TOKEN(_FILE);
#  - with GAZE_SERVER__TOKEN_FILE (a Docker secret) it must start on the simulator,
#    answer `gaze healthcheck` (the HEALTHCHECK), keep the groups dialout and video (the
#    serial port, the webcam), write its state into the volume and nothing outside it,
#    and stop on SIGTERM;
#  - where `ip netns` works it runs in its own network namespace on a veth pair, reached
#    through a port mapping as `docker run -p` makes one (a userland forwarder on the
#    host's 127.0.0.1, as docker-proxy; the container's address for a DNAT'd LAN client):
#    the API and the page must answer http://127.0.0.1:<port> and http://<LAN address>:8080
#    although the connection arrives on the container's own address (issue 38).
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

# The Dockerfile's last stage: its ENV, USER, CMD, HEALTHCHECK and the user its RUN
# creates (useradd's --uid, --gid, --groups), as JSON.
stage=$(python3 - "$here/Dockerfile" <<'PY'
import json, re, sys
lines = open(sys.argv[1]).read().replace("\\\n", " ").splitlines()
last = max(i for i, l in enumerate(lines) if l.startswith("FROM "))
env, user, cmd, health, made = {}, None, None, None, None
for l in lines[last:]:
    if l.startswith("ENV "):
        k, v = l[4:].split("=", 1); env[k.strip()] = v.strip()
    elif l.startswith("USER "):
        user = l[5:].strip()
    elif l.startswith("CMD "):
        cmd = json.loads(l[4:])
    elif l.startswith("HEALTHCHECK "):
        health = json.loads(re.sub(r"^.*?CMD ", "", l))
    elif l.startswith("RUN ") and "useradd" in l:
        u = l[l.index("useradd"):].split("&&")[0].split(";")[0]
        opt = lambda o: (re.search(r"--" + o + r"[ =](\S+)", u) or [None, ""])[1]
        made = {"name": u.split()[-1], "uid": opt("uid"), "gid": opt("gid"),
                "groups": [g for g in opt("groups").split(",") if g]}
print(json.dumps({"env": env, "user": user, "cmd": cmd, "health": health, "made": made}))
PY
)
field() { python3 -c 'import json,sys; d=json.loads(sys.argv[1]); print(eval(sys.argv[2]))' "$stage" "$1"; }
user=$(field 'd["user"]')
mapfile -t envs < <(field '"\n".join(f"{k}={v}" for k, v in d["env"].items())')
mapfile -t cmd < <(field '"\n".join(d["cmd"])')
mapfile -t health < <(field '"\n".join(d["health"])')
[[ $(field 'd["made"] is not None') == True ]] || fail "the Dockerfile's last stage creates no user (useradd)"
made_name=$(field 'd["made"]["name"]'); made_uid=$(field 'd["made"]["uid"]'); made_gid=$(field 'd["made"]["gid"]')
mapfile -t made_groups < <(field '"\n".join(d["made"]["groups"])')
# Docker: `USER uid:gid` (or name:group) sets exactly those ids and no supplementary groups;
# `USER uid` or `USER name` takes the primary group from /etc/passwd and the supplementary
# groups from /etc/group.
[[ $user != *:* ]] || fail "the Dockerfile's USER ($user) names a group: Docker then drops the \
supplementary groups (${made_groups[*]}), and the serial port and webcam cannot be opened; write USER $made_uid"
[[ $user == "$made_uid" || $user == "$made_name" ]] \
  || fail "the Dockerfile's USER ($user) is not the user its RUN creates ($made_name, uid $made_uid)"
[[ $made_uid != 0 ]] || fail "the image runs as root"
# The groups of debian:bookworm-slim (base-passwd's fixed ids) that the image's user joins.
declare -A base_gid=([dialout]=20 [video]=44 [audio]=29 [plugdev]=46)
gids=()
for g in "${made_groups[@]}"; do
  [[ -n ${base_gid[$g]:-} ]] || fail "the image's user joins $g, which this check does not know in debian:bookworm-slim"
  gids+=("${base_gid[$g]}")
done
userspec="$made_uid:$made_gid"
groups_csv=$(IFS=,; echo "${gids[*]}")

root=$(mktemp -d /tmp/gaze-container.XXXXXX)
chmod 0755 "$root"
pid=""; fwd=""; ns=""
cleanup() {
  [[ -n $pid ]] && kill -9 "$pid" 2>/dev/null
  [[ -n $fwd ]] && kill "$fwd" 2>/dev/null
  [[ -n $ns ]] && ip netns del "$ns" 2>/dev/null
  rm -rf "$root"
}
trap cleanup EXIT
bash "$here/scripts/runtime-root.sh" "$bin" "$lib" "$root"
# What debian:bookworm-slim brings: the C/C++ runtime and the dynamic loader.
while read -r path; do
  mkdir -p "$root$(dirname "$path")"; cp -L "$path" "$root$path"
done < <(LD_LIBRARY_PATH="$lib" ldd "$bin" | awk '$2 == "=>" && $3 !~ /libtorch/ {print $3} $1 ~ /^\// {print $1}')
mkdir -p "$root/tmp" "$root/run/secrets" "$root/etc"; chmod 1777 "$root/tmp"
# The base image's users and groups, with what the Dockerfile's useradd adds.
{ echo "root:x:0:0:root:/root:/bin/bash"; echo "$made_name:x:$made_uid:$made_gid::/var/lib/gaze:/usr/sbin/nologin"; } >"$root/etc/passwd"
{ echo "root:x:0:"; for g in "${!base_gid[@]}"; do
    members=""; for m in "${made_groups[@]}"; do [[ $m == "$g" ]] && members=$made_name; done
    echo "$g:x:${base_gid[$g]}:$members"
  done; echo "$made_name:x:$made_gid:"; } >"$root/etc/group"
chown "$userspec" "$root/var/lib/gaze"

# The network: its own namespace on a veth pair where `ip netns` works (as Docker's bridge),
# the image's own bind address (0.0.0.0:8080) inside it, and a forwarder on the host's
# loopback as docker-proxy (`-p 127.0.0.1:<port>:8080`). Elsewhere the host's network, on
# a free port.
port=$(python3 -c 'import socket; s=socket.socket(); s.bind(("127.0.0.1", 0)); print(s.getsockname()[1])')
netns=()
sub=$(( $$ % 250 + 1 ))
if ip netns add "gaze-check-$$" 2>/dev/null; then
  ns="gaze-check-$$"
  if ip link add "gzh$$" type veth peer name "gzc$$" netns "$ns" \
    && ip addr add "10.213.$sub.1/30" dev "gzh$$" && ip link set "gzh$$" up \
    && ip -n "$ns" addr add "10.213.$sub.2/30" dev "gzc$$" && ip -n "$ns" link set "gzc$$" up \
    && ip -n "$ns" link set lo up; then
    netns=("$(command -v ip)" netns exec "$ns")
  else
    echo "check-container: no veth pair here; the host's network instead"; ip netns del "$ns"; ns=""
  fi
else
  echo "check-container: SKIPPED the port mapping: \`ip netns\` does not work here; the host's network instead"
fi
if [[ -n $ns ]]; then
  image_env=("${envs[@]}")
else
  # `docker run -e GAZE_SERVER__BIND=…` overrides the image's ENV the same way.
  image_env=("${envs[@]}" "GAZE_SERVER__BIND=0.0.0.0:$port")
fi
chroot_bin=$(command -v chroot)
jail=("$chroot_bin" --userspec="$userspec" --groups="$groups_csv" "$root")
run_as() { env -i "${image_env[@]}" "${netns[@]}" "${jail[@]}" "$@"; }

# 1. No token: refuses, and says what to set.
set +e
out=$(run_as "${cmd[@]/#gaze//usr/local/bin/gaze}" 2>&1); rc=$?
set -e
[[ $rc -ne 0 ]] || fail "started without a token"
grep -q "GAZE_SERVER__TOKEN" <<<"$out" && grep -q "GAZE_SERVER__TOKEN_FILE" <<<"$out" \
  || fail "the refusal does not name GAZE_SERVER__TOKEN and GAZE_SERVER__TOKEN_FILE: $out"
echo "check-container: without a token: exit $rc: $(grep -o 'refusing.*' <<<"$out" | head -1)"

# 2. A token file the image's user cannot read (root's, 0600: what `openssl rand > gaze_token`
# under sudo, or a umask 077, leaves): refuses with what to do.
head -c 24 /dev/urandom | od -An -tx1 | tr -d ' \n' > "$root/run/secrets/gaze_token"
chown 0:0 "$root/run/secrets/gaze_token"; chmod 0600 "$root/run/secrets/gaze_token"
image_env+=("GAZE_SERVER__TOKEN_FILE=/run/secrets/gaze_token")
set +e
out=$(run_as "${cmd[@]/#gaze//usr/local/bin/gaze}" 2>&1); rc=$?
set -e
[[ $rc -ne 0 ]] || fail "started with a token file it cannot read"
grep -q "chown $made_uid" <<<"$out" || fail "the unreadable token file's error does not say what to do: $out"
echo "check-container: unreadable token file: exit $rc: $(grep -o 'GAZE_SERVER__TOKEN_FILE.*' <<<"$out" | head -1)"

# 3. With a token file (a Docker secret): starts, healthy, state in the volume only.
chown "$userspec" "$root/run/secrets/gaze_token"; chmod 0400 "$root/run/secrets/gaze_token"
token=$(cat "$root/run/secrets/gaze_token")
touch "$root/.before"
log=$(mktemp)
# `exec` all the way down (subshell → env → ip netns exec → chroot → gaze), so that $! is
# gaze itself: the SIGTERM below, and the clean-up's kill, reach gaze, not a shell that
# would leave it behind.
(exec env -i "${image_env[@]}" "${netns[@]}" "${jail[@]}" "${cmd[@]/#gaze//usr/local/bin/gaze}") >"$log" 2>&1 &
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
# The groups the serial port (dialout) and the webcam (video) need.
have=$(awk '/^Groups:/ {$1=""; print}' "/proc/$pid/status")
for g in "${gids[@]}"; do
  [[ " $have " == *" $g "* ]] || fail "gaze runs without group $g (its groups:$have): --device would be refused"
done
echo "check-container: uid $(awk '/^Uid:/ {print $2}' "/proc/$pid/status"), groups:$have"

# 4. Through the port mapping: the connection arrives on the container's address, the
# client names the Docker host's loopback or LAN address.
if [[ -n $ns ]]; then
  python3 - "$port" "10.213.$sub.2" <<'PY' >/dev/null 2>&1 &
import socket, sys, threading
port, target = int(sys.argv[1]), sys.argv[2]
ls = socket.socket(); ls.setsockopt(socket.SOL_SOCKET, socket.SO_REUSEADDR, 1)
ls.bind(("127.0.0.1", port)); ls.listen(16)
def pipe(a, b):
    try:
        while (d := a.recv(65536)):
            b.sendall(d)
    except OSError:
        pass
    finally:
        for s in (a, b):
            try: s.shutdown(socket.SHUT_RDWR)
            except OSError: pass
while True:
    c, _ = ls.accept()
    u = socket.create_connection((target, 8080))
    for a, b in ((c, u), (u, c)):
        threading.Thread(target=pipe, args=(a, b), daemon=True).start()
PY
  fwd=$!
  python3 - "$port" "10.213.$sub.2" "$token" <<'PY' || fail "the API or the page refused an address behind the port mapping"
import http.client, sys, time
port, container, token = int(sys.argv[1]), sys.argv[2], sys.argv[3]
def ask(addr, host, path, auth=True):
    for _ in range(50):
        try:
            c = http.client.HTTPConnection(addr[0], addr[1], timeout=10)
            c.putrequest("GET", path, skip_host=True)
            c.putheader("Host", host)
            if auth: c.putheader("Authorization", "Bearer " + token)
            c.endheaders()
            r = c.getresponse(); body = r.read()
            return r.status, body
        except ConnectionRefusedError:
            time.sleep(0.2)
    raise SystemExit(f"nothing listens at {addr}")
cases = [
    # http://127.0.0.1:<port> on the Docker host: docker-proxy's connection.
    (("127.0.0.1", port), f"127.0.0.1:{port}", 200),
    (("127.0.0.1", port), f"localhost:{port}", 200),
    # http://<the host's LAN address>:8080 from the network: DNAT'd to the container.
    ((container, 8080), "192.168.1.20:8080", 200),
    # A name still needs server.allowed_hosts (DNS rebinding).
    (("127.0.0.1", port), f"rebind.example:{port}", 421),
]
bad = []
for addr, host, want in cases:
    for path in ["/api/v1/state", "/"]:
        got, body = ask(addr, host, path)
        print(f"check-container: GET {path} Host {host} via {addr[0]}:{addr[1]}: {got}", file=sys.stderr)
        if got != want:
            bad.append(f"{path} with Host {host}: {got} (wanted {want}): {body[:200]!r}")
# Reads need the token (one is set).
got, _ = ask(("127.0.0.1", port), f"127.0.0.1:{port}", "/api/v1/state", auth=False)
if got != 401:
    bad.append(f"a read without the token: {got}, wanted 401")
if bad:
    print("\n".join(bad), file=sys.stderr); sys.exit(1)
PY
  echo "check-container: through the port mapping (127.0.0.1:$port -> 10.213.$sub.2:8080): API and page answer by address"
fi

for _ in $(seq 1 60); do [[ -e $root/var/lib/gaze/models/dataset/store.json ]] && break; sleep 0.5; done
[[ -e $root/var/lib/gaze/models/dataset/store.json ]] || fail "no dataset store in the volume"
owner=$(stat -c %u:%g "$root/var/lib/gaze/models/dataset/store.json")
[[ $owner == "$userspec" ]] || fail "the volume's files belong to $owner, not $userspec"
outside=$(find "$root" -newer "$root/.before" -not -path "$root/var/lib/gaze*" -not -path "$root/tmp*" \
  -not -path "$root/run*" -not -path "$root" -print)
[[ -z $outside ]] || fail "gaze wrote outside its volume: $outside"
kill -TERM "$pid"
for _ in $(seq 1 40); do kill -0 "$pid" 2>/dev/null || break; sleep 0.5; done
kill -0 "$pid" 2>/dev/null && fail "gaze did not stop within 20 s of SIGTERM"
wait "$pid" || true
pid=""
grep -q "$token" "$log" && fail "the token appears in the log"
grep -q $'\e\\[' "$log" && fail "the log has ANSI colour codes, though its output is no terminal"
echo "check-container: passed (user $user = $userspec, groups $groups_csv, port $port; volume: $(find "$root/var/lib/gaze" -type f | wc -l) files)"
