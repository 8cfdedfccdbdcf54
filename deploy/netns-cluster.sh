#!/usr/bin/env bash
# A learner and N workers on this machine, each in its own network
# namespace, talking over zenoh as they would across hosts:
#
#   deploy/netns-cluster.sh N [EXP.toml]      (default: deploy/experiments/toy.toml)
#
# A hub namespace holds a bridge; host 0 (the learner, 10.77.0.1) and hosts
# 1..N (the workers, 10.77.0.2 …) are joined to it by veth pairs, the layout
# of the network-namespace test harness (tests/tests/util/netns.rs). The
# learner listens on tcp/10.77.0.1:7447 and waits for the N workers; the
# script runs the experiment to the end and prints the run directory.
# Whatever way the script ends (also Ctrl-C or SIGTERM), it stops its
# processes (SIGTERM, so the learner checkpoints its current iteration if
# it can within 10 s, then SIGKILL) and deletes its namespaces; an
# interrupted run continues with `curio resume DIR`.
#
# Environment:
#   CURIO_BIN_DIR   where `curio` and `curio-worker` are (default target/release)
#   CURIO_OUT       the directory for the run and the logs (default a new one under $TMPDIR)
#   CURIO_TASK      the workers' task (default the experiment's [task] id)
#   CURIO_THREADS   threads per worker (default 1)
#
# Needs root (network namespaces) and iproute2.
set -euo pipefail

usage() {
    echo "usage: $0 N [EXP.toml]   (N workers, 1 to 252)" >&2
    exit 2
}
if [ $# -lt 1 ] || [ $# -gt 2 ]; then usage; fi
n=$1
case $n in '' | *[!0-9]*) usage ;; esac
if [ "$n" -lt 1 ] || [ "$n" -gt 252 ]; then usage; fi

root=$(cd "$(dirname "$0")/.." && pwd)
exp=${2:-$root/deploy/experiments/toy.toml}
bin=${CURIO_BIN_DIR:-$root/target/release}
threads=${CURIO_THREADS:-1}
port=7447
learner_addr=10.77.0.1

fail() {
    echo "netns-cluster: $*" >&2
    exit 1
}
[ "$(id -u)" -eq 0 ] || fail "network namespaces need root (or CAP_SYS_ADMIN and CAP_NET_ADMIN)"
command -v ip >/dev/null || fail "ip is missing: install iproute2"
for b in curio curio-worker; do
    [ -x "$bin/$b" ] || fail "$bin/$b is missing: build with \`cargo build --release\` or set CURIO_BIN_DIR"
done
[ -f "$exp" ] || fail "$exp: no such experiment file"
task=${CURIO_TASK:-$(sed -n '/^\[task\]/,/^\[/s/^id *= *"\([^"]*\)".*/\1/p' "$exp" | head -n 1)}
[ -n "$task" ] || fail "$exp has no [task] id: set CURIO_TASK"

prefix=curio-nc-
base=$prefix$$
hub=$base-hub
pids=()

ours() {
    ip netns list | awk '{ print $1 }' | grep -e "^$base-" || true
}

# Stops the processes (SIGTERM, then SIGKILL after 10 s) and deletes the
# namespaces; runs on every exit.
cleanup() {
    local rc=$?
    trap - EXIT INT TERM
    set +e
    for pid in "${pids[@]}"; do
        kill -TERM "$pid" 2>/dev/null
    done
    local deadline=$((SECONDS + 10))
    for pid in "${pids[@]}"; do
        while kill -0 "$pid" 2>/dev/null && [ "$SECONDS" -lt "$deadline" ]; do
            sleep 0.1
        done
    done
    for ns in $(ours); do
        ip netns pids "$ns" 2>/dev/null | xargs -r kill -KILL 2>/dev/null
        ip netns delete "$ns"
    done
    exit "$rc"
}
trap cleanup EXIT
trap 'exit 130' INT
trap 'exit 143' TERM

# Namespaces of earlier runs of this script that died without cleaning up.
for ns in $(ip netns list | awk '{ print $1 }' | grep -e "^$prefix" || true); do
    pid=${ns#"$prefix"}
    pid=${pid%%-*}
    [ -d "/proc/$pid" ] || ip netns delete "$ns"
done

ip netns add "$hub"
ip -n "$hub" link set lo up
ip -n "$hub" link add br0 type bridge
ip -n "$hub" link set br0 up
for i in $(seq 0 "$n"); do
    ns=$base-$i
    ip netns add "$ns"
    ip -n "$ns" link set lo up
    ip -n "$hub" link add "h$i" type veth peer name eth0 netns "$ns"
    ip -n "$hub" link set "h$i" master br0
    ip -n "$hub" link set "h$i" up
    ip -n "$ns" addr add "10.77.0.$((i + 1))/24" dev eth0
    ip -n "$ns" link set eth0 up
done

work=${CURIO_OUT:-$(mktemp -d "${TMPDIR:-/tmp}/curio-netns-XXXXXX")}
out=$work/$(basename "$exp" .toml)
logs=$work/logs
mkdir -p "$logs"

echo "learner on $learner_addr:$port, $n worker(s) of task $task; logs in $logs"
ip netns exec "$base-0" "$bin/curio" run "$exp" --out "$out" --listen "tcp/$learner_addr:$port" \
    --workers 0 --min-workers "$n" >"$logs/learner.log" 2>&1 &
learner=$!
pids+=("$learner")
for i in $(seq 1 "$n"); do
    ip netns exec "$base-$i" "$bin/curio-worker" --connect "tcp/$learner_addr:$port" --task "$task" \
        --threads "$threads" --name "w$i" >"$logs/worker-$i.log" 2>&1 &
    pids+=("$!")
done

rc=0
wait "$learner" || rc=$?
if [ "$rc" -ne 0 ]; then
    echo "netns-cluster: the learner exited with $rc; its log:" >&2
    tail -n 20 "$logs/learner.log" >&2
    exit "$rc"
fi
tail -n 2 "$logs/learner.log"
echo "run directory: $out"
