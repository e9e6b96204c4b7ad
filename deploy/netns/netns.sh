#!/usr/bin/env bash
# Network namespaces for a one-machine "multi-host" test bed: op, chan, slave, mon and router, each with its
# own network stack, joined by veth pairs to a bridge that lives INSIDE the router namespace (the root
# namespace's network is never touched). Private subnet, default 10.213.0.0/24:
#
#   router 10.213.0.1 (bridge)   op 10.213.0.2   chan 10.213.0.3   slave 10.213.0.4   mon 10.213.0.5
#   (mon: a monitoring host, for `teleop monitor` and `teleop summarize` with the viewer certificate)
#
#   deploy/netns/netns.sh up                     create (idempotent: an existing bed is rebuilt)
#   deploy/netns/netns.sh down                   remove everything (idempotent)
#   deploy/netns/netns.sh exec op -- CMD ARGS    run CMD inside namespace op (op|chan|slave|mon|router)
#   deploy/netns/netns.sh run -- CMD ARGS        up, run CMD (in the root namespace; it uses `exec`), down
#   deploy/netns/netns.sh status                 list namespaces and addresses
#
# Environment: NETNS_PREFIX (default "tp": namespaces tp-op, tp-chan, ...), NETNS_SUBNET (default
# "10.213.0", a /24), NETEM (optional netem spec applied on each host's link, e.g. "delay 5ms 1ms").
# Needs root (or CAP_NET_ADMIN + CAP_SYS_ADMIN) and iproute2.
set -euo pipefail

prefix=${NETNS_PREFIX:-tp}
subnet=${NETNS_SUBNET:-10.213.0}
hosts=(op chan slave mon)
declare -A ip=([router]=1 [op]=2 [chan]=3 [slave]=4 [mon]=5)

ns() { echo "$prefix-$1"; }
br="${prefix}br"

down() {
    for h in router "${hosts[@]}"; do
        if ip netns list | grep -qw "$(ns "$h")"; then ip netns del "$(ns "$h")"; fi
    done
    # veth ends die with their namespace; nothing is left in the root namespace.
}

up() {
    down
    trap 'echo "netns.sh: setup failed, cleaning up" >&2; down' ERR
    for h in router "${hosts[@]}"; do
        ip netns add "$(ns "$h")"
        ip -n "$(ns "$h")" link set lo up
    done
    local r; r=$(ns router)
    ip -n "$r" link add "$br" type bridge
    ip -n "$r" addr add "$subnet.${ip[router]}/24" dev "$br"
    ip -n "$r" link set "$br" up
    for h in "${hosts[@]}"; do
        # Created inside the router namespace, then one end is moved: no interface ever sits in root.
        local a="${prefix}-$h-r" b="${prefix}-$h"
        ip -n "$r" link add "$a" type veth peer name "$b"
        ip -n "$r" link set "$b" netns "$(ns "$h")"
        ip -n "$r" link set "$a" master "$br"
        ip -n "$r" link set "$a" up
        ip -n "$(ns "$h")" addr add "$subnet.${ip[$h]}/24" dev "$b"
        ip -n "$(ns "$h")" link set "$b" up
        if [[ -n "${NETEM:-}" ]]; then
            # shellcheck disable=SC2086
            ip netns exec "$(ns "$h")" tc qdisc add dev "$b" root netem $NETEM
        fi
    done
    trap - ERR
}

status() {
    for h in router "${hosts[@]}"; do
        if ip netns list | grep -qw "$(ns "$h")"; then
            echo "$(ns "$h"): $(ip -n "$(ns "$h")" -4 -o addr show | awk '$2 != "lo" {print $2, $4}' | xargs)"
        else
            echo "$(ns "$h"): absent"
        fi
    done
}

cmd=${1:-}
shift || true
case "$cmd" in
    up) up; status ;;
    down) down ;;
    status) status ;;
    exec)
        h=${1:?usage: netns.sh exec op|chan|slave|mon|router -- CMD}; shift
        [[ "${1:-}" == "--" ]] && shift
        exec ip netns exec "$(ns "$h")" "$@"
        ;;
    run)
        [[ "${1:-}" == "--" ]] && shift
        trap down EXIT INT TERM
        up
        "$@"
        ;;
    *) echo "usage: $0 up|down|status|exec NS -- CMD|run -- CMD" >&2; exit 2 ;;
esac
