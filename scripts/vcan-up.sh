#!/usr/bin/env bash
# vcan-up.sh: create SocketCAN virtual CAN interfaces and bring them up.
#
#   usage: sudo scripts/vcan-up.sh [NAME...]        (default: vcan0)
#          sudo scripts/vcan-up.sh vcan0 vcan1
#
# Idempotent: an interface that already exists (and is a vcan) is only set up, so running it
# twice is fine. Prints one line saying what it did. Exits 1 with a one-line error when not
# run as root, when the vcan kernel module cannot be loaded (a kernel without CAN support:
# use scripts/vcan-vm.sh there), or when NAME exists but is not a vcan interface; exits 2 on
# a bad argument.
set -euo pipefail

prog=${0##*/}
die() { echo "$prog: error: $1" >&2; exit "${2:-1}"; }

case ${1:-} in
  -h|--help) sed -n '2,/^set -/{/^set -/d;s/^# \{0,1\}//;p}' "$0"; exit 0 ;;
  -*) die "unknown option $1 (usage: $prog [NAME...])" 2 ;;
esac

names=("$@")
((${#names[@]})) || names=(vcan0)
for name in "${names[@]}"; do
  # IFNAMSIZ is 16 including the terminating NUL; keep to characters ip(8) accepts unquoted
  [[ $name =~ ^[A-Za-z0-9_.-]{1,15}$ ]] || die "bad interface name '$name' (1-15 of A-Z a-z 0-9 _ . -)" 2
done

[[ $(id -u) -eq 0 ]] || die "must run as root to create network interfaces (try: sudo $0 ${names[*]})"
command -v ip >/dev/null 2>&1 || die "'ip' not found (install iproute2)"

# The module may already be loaded, or built into the kernel: both show in /sys/module.
if [[ ! -d /sys/module/vcan ]]; then
  command -v modprobe >/dev/null 2>&1 || die "the vcan module is not loaded and modprobe is missing (install kmod)"
  if ! err=$(modprobe vcan 2>&1); then
    err=${err//$'\n'/; }
    die "modprobe vcan failed (${err:-no reason given}): this kernel has no vcan support; run the command inside scripts/vcan-vm.sh instead"
  fi
fi

is_vcan() {   # `ip -details` names the link kind as a word of its own: "... vcan addrgenmode ..."
  local info
  info=$(ip -details -oneline link show dev "$1" 2>/dev/null) && [[ $info =~ [[:space:]]vcan[[:space:]] ]]
}

report=()
for name in "${names[@]}"; do
  what="(existed)"
  if [[ ! -e /sys/class/net/$name ]]; then
    if err=$(ip link add dev "$name" type vcan 2>&1); then
      what="(created)"
    elif [[ ! -e /sys/class/net/$name ]]; then    # not a race with another invocation: a real failure
      die "cannot create $name: ${err//$'\n'/; }"
    fi
  fi
  is_vcan "$name" || die "$name exists but is not a vcan interface (leaving it alone)"
  err=$(ip link set dev "$name" up 2>&1) || die "cannot bring $name up: ${err//$'\n'/; }"
  flags=$(<"/sys/class/net/$name/flags")
  (( flags & 0x1 )) || die "$name did not come up (flags $flags)"
  report+=("$name $what")
done

summary=$(IFS=,; echo "${report[*]}")
echo "$prog: up: ${summary//,/, }"
