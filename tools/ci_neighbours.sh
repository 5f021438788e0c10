#!/usr/bin/env bash
# The README's test command (`make test`) on a fresh clone, on a busy machine that also runs ROS 2:
#   * two CPU-bound processes (busy loops) for the whole run,
#   * another ROS 2 graph beside it: a simulator and a controller of this project in the default domain 0
#     (LOCALHOST discovery), as a user's running system would be,
#   * a fresh clone (git clone of this repository's HEAD into a temporary directory), so that only what is
#     committed is tested and `make test` starts with `make setup` from nothing, as CI does.
# Everything it starts is stopped at the end (trap on EXIT, INT and TERM), by PID / process group: the
# suite itself runs in the background in a session of its own and the script waits for it, so a SIGTERM or
# Ctrl-C of the script stops the suite at once (bash runs a trap only after a foreground command ends).
#
#   tools/ci_neighbours.sh [--keep] [--repo DIR] [--command CMD]
#
# --command runs CMD in the clone instead of `make test` (e.g. "make setup && . ./env.sh && python -m
# pytest tests/topic -q" for a part of the suite, or "true" to check the neighbours alone).
# The neighbour graph runs from this checkout's installed workspace (make setup must have been run here).
# The test run gets the caller's ROS_DOMAIN_ID if one is exported, else `make test` picks its own (as a
# shell without ROS_DOMAIN_ID would); export ROS_DOMAIN_ID=0 to mimic a user whose system runs in 0.
# Output: $WORK/make_test.log (the whole run), $WORK/load_sampler.log (load average every 30 s), a summary on
# stdout with the failed tests; exit status: that of `make test`.  --keep keeps the clone ($WORK/clone);
# by default only the logs stay.  Run it under `nice -n 10` on a shared machine (its children inherit).
set -euo pipefail

HERE="$(cd "$(dirname "${BASH_SOURCE[0]}")/.." && pwd)"
REPO="$HERE"
KEEP=0
CMD="make test"
while [ $# -gt 0 ]; do
    case "$1" in
        --keep) KEEP=1 ;;
        --repo) shift; REPO="$(cd "${1:?--repo needs a directory}" && pwd)" ;;
        --command) shift; CMD="${1:?--command needs a command}" ;;
        -h|--help) sed -n '2,20p' "${BASH_SOURCE[0]}" | sed 's/^# \{0,1\}//'; exit 0 ;;
        *) echo "ci_neighbours: unknown argument: $1 (see --help)" >&2; exit 2 ;;
    esac
    shift
done
[ -f "$REPO/env.sh" ] && [ -x "$REPO/.venv/bin/python" ] \
    || { echo "ci_neighbours: $REPO has no set-up workspace (run make setup there first)" >&2; exit 2; }

WORK="$(mktemp -d "${TMPDIR:-/tmp}/cartpend_ci_neighbours.XXXXXX")"
PIDS=()            # process-group leaders started with setsid
say() { printf 'ci_neighbours: %s\n' "$*"; }

cleanup() {
    local rc=$? pid
    trap - EXIT INT TERM
    for pid in "${PIDS[@]}"; do
        kill -TERM -- "-$pid" 2>/dev/null || kill -TERM "$pid" 2>/dev/null || true
    done
    for pid in "${PIDS[@]}"; do
        for _ in $(seq 50); do kill -0 "$pid" 2>/dev/null || break; sleep 0.1; done
        kill -KILL -- "-$pid" 2>/dev/null || true
    done
    wait 2>/dev/null || true
    if [ "$KEEP" = 0 ] && [ -d "$WORK/clone" ]; then rm -rf "$WORK/clone"; fi
    say "stopped everything it started; logs in $WORK"
    exit "$rc"
}
trap cleanup EXIT
trap 'exit 130' INT
trap 'exit 143' TERM

start() { # start "$@" in a session (process group) of its own, output to the log named by $LOGNAME_
    setsid "$@" >"$WORK/$LOGNAME_.log" 2>&1 < /dev/null &
    PIDS+=("$!")
}
wait_for() { # wait for the background process $1 (a trapped signal interrupts `wait` at once)
    local rc=0
    wait "$1" || rc=$?
    return "$rc"
}

# ---- two CPU-bound processes ------------------------------------------------------------------------
for i in 1 2; do
    LOGNAME_="hog$i" start bash -c 'while :; do :; done'
done
say "two CPU hogs: PIDs ${PIDS[*]}"

# ---- the neighbour graph: simulator + controller in domain 0 ----------------------------------------
neighbour() {
    # shellcheck disable=SC1091
    (cd "$REPO" && . ./env.sh >/dev/null && export ROS_DOMAIN_ID=0 ROS_AUTOMATIC_DISCOVERY_RANGE=LOCALHOST \
        && exec "$@")
}
LAB="$REPO/ros2_ws/src/cartpend_bringup/config/lab.yaml"
LOGNAME_=neighbour_simulator start bash -c "$(declare -f neighbour); REPO='$REPO'; neighbour simulator --ros-args --params-file '$LAB'"
LOGNAME_=neighbour_controller start bash -c "$(declare -f neighbour); REPO='$REPO'; neighbour controller --ros-args --params-file '$LAB' -p controller:=lqr_hanging"
# wait until the graph runs: joint_states published and subscribed in domain 0
cat >"$WORK/neighbour_check.py" <<'EOF'
import time, rclpy
rclpy.init()
node = rclpy.create_node("ci_neighbours_check")
end = time.monotonic() + 120
while time.monotonic() < end and not (node.count_publishers("/joint_states") and node.count_subscribers("/joint_states")):
    time.sleep(0.5)
ok = bool(node.count_publishers("/joint_states") and node.count_subscribers("/joint_states"))
node.destroy_node(); rclpy.shutdown()
raise SystemExit(0 if ok else 1)
EOF
LOGNAME_=neighbour_check start bash -c "$(declare -f neighbour); REPO='$REPO'; neighbour python '$WORK/neighbour_check.py'"
wait_for "${PIDS[-1]}" || { say "the domain-0 neighbour graph did not come up (logs: $WORK/neighbour_*.log)"; exit 3; }
say "domain-0 graph up: simulator and controller (logs in $WORK)"

# ---- load average, every 30 s -----------------------------------------------------------------------
LOGNAME_=load_sampler start bash -c 'while :; do echo "$(date -u +%T) $(cut -d" " -f1-3 /proc/loadavg)"; sleep 30; done'
LOADLOG="$WORK/load_sampler.log"

# ---- the fresh clone and the README's test command -------------------------------------------------
git clone --quiet "$REPO" "$WORK/clone"
say "fresh clone of $(git -C "$WORK/clone" log --oneline -1) in $WORK/clone"
say "running '$CMD' there (log: $WORK/make_test.log) ..."
t0=$(date +%s)
# a clean environment, as a CI job or a new shell has (nothing of this checkout's env.sh); in the background
# in a session of its own (stopped with the rest by cleanup), so that this script's traps run at once
cd "$WORK/clone"
LOGNAME_=make_test start env -i HOME="$HOME" PATH=/usr/local/sbin:/usr/local/bin:/usr/sbin:/usr/bin:/sbin:/bin \
    LANG=C.UTF-8 TERM=dumb TMPDIR="${TMPDIR:-/tmp}" ${ROS_DOMAIN_ID:+ROS_DOMAIN_ID="$ROS_DOMAIN_ID"} bash -c "$CMD"
cd "$HERE"
SUITE=${PIDS[-1]}
say "the suite runs as PID $SUITE (a session of its own)"
RC=0
wait_for "$SUITE" || RC=$?
t1=$(date +%s)

# ---- were the neighbours still there? ---------------------------------------------------------------
alive=()
for i in 0 1 2 3; do kill -0 "${PIDS[$i]}" 2>/dev/null && alive+=("yes") || alive+=("NO"); done
say "'$CMD' exit status $RC after $(( (t1 - t0) / 60 )) min $(( (t1 - t0) % 60 )) s"
say "alive at the end: hog1 ${alive[0]}, hog2 ${alive[1]}, domain-0 simulator ${alive[2]}, controller ${alive[3]}"
say "load average (1, 5, 15 min) during the run: $(awk '{print $2}' "$LOADLOG" | sort -n | sed -n '1p;$p' | paste -sd'-' -) (1 min, min-max), samples in $LOADLOG"
grep -E '^(FAILED|ERROR) |^=+ .*(passed|failed|error).* =+$' "$WORK/make_test.log" || tail -n 20 "$WORK/make_test.log"
exit "$RC"
