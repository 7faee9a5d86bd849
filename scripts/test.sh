#!/usr/bin/env bash
# Run the whole test suite: three pytest processes side by side where network namespaces are allowed
# (`unshare -rn`), then the `quiet` tests (wall-clock timing) alone; else the two groups in turn.
# Arguments go to every pytest process.
#
# djitellopy binds UDP 8889, 8890 and 11111 on all interfaces once per process and never lets go. Tests that
# use djitellopy in the pytest process itself are marked `tello` and run in a process of their own; tests
# that start a child process using djitellopy (the `fly` command end to end) start it in a namespace of its
# own or run in a process whose own process never binds those ports.
#
# Side by side, each process has a network namespace of its own (loopback only), so one's djitellopy ports,
# Zenoh endpoints and mock Tello addresses never meet another's. Part 0 stays in the host's namespace: its
# `host_netns` tests create named namespaces (`ip netns add`), which a user namespace may not. The split is
# tests/conftest.py's `--shard`.
set -uo pipefail
cd "$(dirname "$0")/.."

# verdict RC_OUTSIDE_TELLO... -- RC_TELLO...: rc 5 is pytest's "no test selected", which a narrowed run (a
# file, -k) gives a part legitimately; the run fails on any other failure, or if nothing ran outside the
# tello group at all.
verdict() {
  local outside_ran=0 worst=0 rc
  while [ "$1" != "--" ]; do
    rc=$1; shift
    [ "$rc" -eq 5 ] || outside_ran=1
    [ "$rc" -eq 5 ] || [ "$rc" -eq 0 ] || worst=$rc
  done
  shift
  for rc in "$@"; do [ "$rc" -eq 5 ] || [ "$rc" -eq 0 ] || worst=$rc; done
  [ "$outside_ran" -eq 1 ] || { echo "no test collected outside the 'tello' group"; return 1; }
  return "$worst"
}

# A network namespace of its own (loopback only) for the command that follows.
NAMESPACE=(unshare -rn sh -c 'ip link set lo up && exec "$@"' sh)

if ! command -v unshare >/dev/null || ! "${NAMESPACE[@]}" true 2>/dev/null; then
  echo "no network namespace here (unshare -rn): running the two groups in turn"
  python -m pytest -m "not tello" "$@"; outside=$?
  python -m pytest -m tello "$@"; tello=$?
  verdict "$outside" -- "$tello"
  exit $?
fi

work=$(mktemp -d -t tello-npe-tests.XXXXXX)
# part N host|own PYTEST_ARGS...: becomes one pytest process (exec, so that `$!` of `part ... &` is that
# process and a kill reaches it; run it in a subshell otherwise), its temporary files in $work/tmpN and no
# .pytest_cache, which parallel processes would race on.
part() {
  local n=$1 where=$2; shift 2
  local cmd=(python -m pytest -p no:cacheprovider --basetemp "$work/tmp$n" "$@")
  [ "$where" = own ] && cmd=("${NAMESPACE[@]}" "${cmd[@]}")
  exec "${cmd[@]}"
}
names=("tests outside the tello group, part 1 of 2 (host namespace)"
       "tests outside the tello group, part 2 of 2 (own namespace)"
       "the tello group (own namespace)")
part 0 host -m "not tello and not quiet" --shard 0/2 "$@" >"$work/0.log" 2>&1 &
pids=($!)
part 1 own -m "not tello and not quiet" --shard 1/2 "$@" >"$work/1.log" 2>&1 &
pids+=($!)
part 2 own -m "tello and not quiet" "$@" >"$work/2.log" 2>&1 &
pids+=($!)
# Background jobs of a script ignore Ctrl-C: pass an interrupt on, or they would run on unseen.
trap 'kill "${pids[@]}" 2>/dev/null; exit 130' INT TERM

start=$(date +%s)
codes=()
for i in 0 1 2; do
  wait "${pids[$i]}"; codes+=($?)
  echo "=== ${names[$i]}: exit ${codes[$i]}, done $(( $(date +%s) - start )) s after the start"
  cat "$work/$i.log"
done
trap - INT TERM
echo "=== the quiet tests (wall-clock timing), alone"
(part 3 own -m "quiet and not tello" "$@"); quiet_outside=$?
(part 4 own -m "quiet and tello" "$@"); quiet_tello=$?
echo "=== all done $(( $(date +%s) - start )) s after the start"
verdict "${codes[0]}" "${codes[1]}" "$quiet_outside" -- "${codes[2]}" "$quiet_tello"; rc=$?
if [ "$rc" -eq 0 ]; then rm -rf "$work"; else echo "the tests' temporary files are kept in $work"; fi
exit "$rc"
