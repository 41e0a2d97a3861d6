#!/usr/bin/env bash
# `make test`: builds every test target, then runs the suite in two lanes at once.
#
#   computing  the library's and the binary's unit tests and every test binary not named
#              below (tests/daemon, and any added later), on this terminal, at a lower
#              priority (nice), so that it takes the cores the other lane leaves;
#              tests/daemon's two longest tests in a process of their own beside it
#              (`daemon_long`, into target/test-daemon-long.log);
#   waiting    tests/api, tests/integrations and tests/hardware, whose tests mostly wait
#              (on sockets, timers, a browser, child processes: about a third of their wall
#              time is CPU), with more test threads, then the computing binaries named in
#              `later` (tests/model) at the computing lane's priority: the waiting binaries
#              end in about 5 of the computing lane's 9 minutes, and tests/model fills the
#              rest beside tests/daemon instead of after it. Into target/test-waiting.log,
#              printed when both lanes are done.
#
# Cargo runs test binaries one after another, each on as many test threads as cores; a
# 2-core machine spent most of the suite's 23 minutes waiting. The lanes let the waiting
# tests overlap the computing ones (see docs/ARCHITECTURE.md, "Tests").
#
# Environment: CARGO (default cargo), GAZE_TEST_THREADS (the computing lane's test threads,
# default: libtest's, one per core), GAZE_TEST_WAITING_THREADS (default 8); arguments are
# passed to every test binary (e.g. `scripts/test.sh --include-ignored`).
set -uo pipefail
cd "$(dirname "$0")/.."
cargo=${CARGO:-cargo}

waiting=(api integrations hardware)
later=(model)
computing=()
for t in tests/*.rs tests/*/main.rs; do
  [[ -e $t ]] || continue
  name=${t#tests/}
  name=${name%/main.rs}
  name=${name%.rs}
  [[ " ${waiting[*]} ${later[*]} " == *" $name "* ]] || computing+=(--test "$name")
done
for name in "${waiting[@]}" "${later[@]}"; do
  [[ -e tests/$name/main.rs || -e tests/$name.rs ]] || {
    echo "error: scripts/test.sh names tests/$name, which is gone" >&2
    exit 1
  }
done

$cargo test --no-run || exit 1

start=$(date +%s)
mkdir -p target
log=target/test-waiting.log
wargs=()
for name in "${waiting[@]}"; do wargs+=(--test "$name"); done
largs=()
for name in "${later[@]}"; do largs+=(--test "$name"); done
threads=()
[[ -n ${GAZE_TEST_THREADS:-} ]] && threads=(--test-threads="$GAZE_TEST_THREADS")
(
  wstatus=0
  $cargo test --no-fail-fast "${wargs[@]}" -- --test-threads="${GAZE_TEST_WAITING_THREADS:-8}" "$@" || wstatus=1
  nice -n 10 $cargo test --no-fail-fast "${largs[@]}" -- "${threads[@]}" "$@" || wstatus=1
  exit "$wstatus"
) >"$log" 2>&1 &
wpid=$!

# tests/daemon's two longest tests (`gaze eval drift --quick`, about 420 s, and the kill -9
# of retraining, about 125 s) run in a process of their own beside the rest of that binary
# (about 490 s, one test at a time): in one process libtest started the first start
# (about 270 s) last, alone, with a core idle. A filter that matches nothing leaves its
# tests to the second process (`--skip`), so none is lost if a name changes.
daemon_long=(eval_drift_quick:: retrain_crash::)
dlog=target/test-daemon-long.log
skips=()
for f in "${daemon_long[@]}"; do skips+=(--skip "$f"); done
have_daemon=0 computing_rest=()
for ((i = 0; i < ${#computing[@]}; i += 2)); do
  if [[ ${computing[i + 1]} == daemon ]]; then have_daemon=1; else computing_rest+=(--test "${computing[i + 1]}"); fi
done
dpid=
if [[ $have_daemon == 1 ]]; then
  nice -n 10 $cargo test --no-fail-fast --test daemon -- --test-threads=1 "${daemon_long[@]}" "$@" >"$dlog" 2>&1 &
  dpid=$!
fi

status=0
nice -n 10 $cargo test --no-fail-fast --lib --bins "${computing_rest[@]}" -- "${threads[@]}" "$@" || status=1
if [[ $have_daemon == 1 ]]; then
  nice -n 10 $cargo test --no-fail-fast --test daemon -- --test-threads=1 "${skips[@]}" "$@" || status=1
fi
nice -n 10 $cargo test --no-fail-fast --doc -- "$@" || status=1
[[ -n $dpid ]] && { wait "$dpid" || status=1; }
computed=$(date +%s)

wait "$wpid" || status=1
end=$(date +%s)
if [[ -n $dpid ]]; then
  echo
  echo "===== tests/daemon's long tests (${daemon_long[*]}), from $dlog ====="
  cat "$dlog"
fi
echo
echo "===== the waiting lane (${waiting[*]}, then ${later[*]}), from $log ====="
cat "$log"
echo
echo "make test: computing lane $((computed - start)) s, waiting lane and all $((end - start)) s;" \
  "$(if [[ $status == 0 ]]; then echo passed; else echo FAILED; fi)"
exit "$status"
