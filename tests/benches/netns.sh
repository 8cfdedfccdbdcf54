#!/usr/bin/env bash
# The zenoh benchmarks of `cluster` across network namespaces: the bench
# (the learner) in one namespace, its worker processes in another, joined
# by a veth pair, as two hosts on one cable. Needs root and iproute2.
#
#   tests/benches/netns.sh [CRITERION FILTER]     (default: net_overhead)
set -euo pipefail
cd "$(dirname "$0")/../.."
filter="${1:-net_overhead}"
a="curio-bench-$$-a"
b="curio-bench-$$-b"
cleanup() {
    ip netns del "$a" 2>/dev/null || true
    ip netns del "$b" 2>/dev/null || true
}
trap cleanup EXIT INT TERM
ip netns add "$a"
ip netns add "$b"
ip -n "$a" link set lo up
ip -n "$b" link set lo up
ip -n "$a" link add eth0 type veth peer name eth0 netns "$b"
ip -n "$a" addr add 10.78.0.1/24 dev eth0
ip -n "$b" addr add 10.78.0.2/24 dev eth0
ip -n "$a" link set eth0 up
ip -n "$b" link set eth0 up
# Build outside the namespace, run inside it.
cargo bench -p curio-tests --bench cluster --locked --no-run
ip netns exec "$a" env CURIO_BENCH_LISTEN=10.78.0.1 CURIO_BENCH_WORKER_NETNS="$b" \
    cargo bench -p curio-tests --bench cluster --locked --offline -- "$filter"
