#!/usr/bin/env bash
# vcan-vm.sh: run one command inside a throwaway Linux VM that has SocketCAN vcan0 and vcan1.
#
#   usage: scripts/vcan-vm.sh [--cwd DIR] -- COMMAND [ARG...]
#   e.g.   scripts/vcan-vm.sh -- /work/venv/bin/python -m pytest tests/test_vcan.py -q
#
# For hosts (and CI) whose kernel has no CAN support. The VM boots Debian's kernel from a
# small busybox initrd, mounts the host's root filesystem over 9p (virtio) and switches to
# it, so COMMAND sees the same files, virtualenvs and tools at the same paths, and what it
# writes lands on the host. Inside, vcan0 and vcan1 are up (scripts/vcan-up.sh) and
# can-utils (candump, cansend, canplayer, ...) is on PATH. COMMAND runs as root in DIR
# (default: the current directory) with PATH, HOME and a few other variables of the caller
# (add more with VCAN_VM_ENV="NAME ..."), stdin /dev/null; its stdout and stderr are streamed
# to ours and its exit code is ours.
#
# First use installs Debian packages (qemu-system-x86 busybox-static cpio kmod can-utils
# iproute2) with apt-get, downloads the linux-image package with `apt-get download`, and
# caches the kernel and an initrd with the 9p/virtio/CAN modules. The build runs under a
# lock, so concurrent invocations are safe; a finished build is never modified.
#
# Environment:
#   VCAN_VM_TIMEOUT  seconds before the VM is killed (default 1200; exit code 124)
#   VCAN_VM_CACHE    cache directory (default ${XDG_CACHE_HOME:-$HOME/.cache}/etc-vcan-vm)
#   VCAN_VM_ACCEL    tcg (software emulation, the default) or kvm. Not auto: where /dev/kvm
#                    exists inside a VM without working nesting (as on our dev machines and
#                    CI), a KVM guest hangs in early boot instead of failing
#   VCAN_VM_MEM      guest memory in MiB (default 2048); VCAN_VM_CPUS (default: host cores, max 4)
#   VCAN_VM_ENV      extra variable names to pass into the VM (NUMBA_CPU_NAME, NUMBA_CPU_FEATURES
#                    and NUMBA_CACHE_DIR always pass: with NUMBA_CPU_NAME=generic on both sides the
#                    guest loads the kernels the host compiled instead of compiling them again,
#                    ten times slower, for its emulated CPU)
#   VCAN_VM_9P_CACHE 9p cache mode of the host root in the guest: loose (default: Python starts
#                    twice as fast; host-side changes made during the run may go unseen) or
#                    none. The job directory (output, exit code) is always uncached.
#
# Exit codes: COMMAND's own; 2 usage; 124 timeout; 125 the VM could not run the command.
set -euo pipefail

prog=${0##*/}
here=$(cd "$(dirname "${BASH_SOURCE[0]}")" && pwd)
FORMAT=3                      # bump when the initrd layout changes: forces a new build
PACKAGES=(qemu-system-x86 busybox-static cpio kmod can-utils iproute2)
MODULES=(virtio_pci 9pnet_virtio 9p virtio_rng vcan vxcan can_raw can_bcm can_gw)

die() { echo "$prog: error: $1" >&2; exit "${2:-125}"; }
usage() { echo "usage: $prog [--cwd DIR] -- COMMAND [ARG...]" >&2; exit 2; }

# -- arguments ----------------------------------------------------------------------------
cwd=$PWD
while (($#)); do
  case $1 in
    --cwd) (($# >= 2)) || usage; cwd=$2; shift 2 ;;
    --cwd=*) cwd=${1#--cwd=}; shift ;;
    -h|--help) sed -n '2,/^set -/{/^set -/d;s/^# \{0,1\}//;p}' "$0"; exit 0 ;;
    --) shift; break ;;
    -*) echo "$prog: unknown option $1" >&2; usage ;;
    *) break ;;
  esac
done
(($#)) || usage
[[ -d $cwd ]] || die "--cwd: no such directory: $cwd" 2
cwd=$(cd "$cwd" && pwd)
timeout_s=${VCAN_VM_TIMEOUT:-1200}
[[ $timeout_s =~ ^[0-9]+$ && $timeout_s -gt 0 ]] || die "VCAN_VM_TIMEOUT must be a positive number of seconds, got '$timeout_s'" 2
mem=${VCAN_VM_MEM:-2048}
cpus=${VCAN_VM_CPUS:-$(nproc)}
[[ $mem =~ ^[0-9]+$ && $cpus =~ ^[1-9][0-9]*$ ]] || die "VCAN_VM_MEM and VCAN_VM_CPUS must be positive integers" 2
((cpus <= 4)) || cpus=4
p9cache=${VCAN_VM_9P_CACHE:-loose}
[[ $p9cache == loose || $p9cache == none ]] || die "VCAN_VM_9P_CACHE must be loose or none" 2
cache=${VCAN_VM_CACHE:-${XDG_CACHE_HOME:-${HOME:-/root}/.cache}/etc-vcan-vm}

# -- host packages (under the lock: two apt-get runs at once fail on apt's own lock) -------
missing_packages() {
  local p
  for p in "${PACKAGES[@]}"; do
    [[ $(dpkg-query -W -f='${db:Status-Status}' "$p" 2>/dev/null) == installed ]] || echo "$p"
  done
}

install_packages() {
  local need
  if ! command -v apt-get >/dev/null 2>&1 || ! command -v dpkg-query >/dev/null 2>&1; then
    command -v qemu-system-x86_64 >/dev/null 2>&1 && find_build && return 0
    die "apt-get is not available: this script installs ${PACKAGES[*]} and the kernel from Debian's packages (or install qemu-system-x86_64 and provide a built $cache by hand)"
  fi
  mapfile -t need < <(missing_packages)
  ((${#need[@]})) || return 0
  [[ $(id -u) -eq 0 ]] || die "missing Debian packages: ${need[*]} (run as root, or: sudo apt-get install ${need[*]})"
  echo "$prog: installing ${need[*]} (first use)" >&2
  if ! DEBIAN_FRONTEND=noninteractive apt-get install -y -qq --no-install-recommends "${need[@]}" >"$cache/apt.log" 2>&1; then
    apt-get update -qq >>"$cache/apt.log" 2>&1 || die "apt-get update failed (see $cache/apt.log)"
    DEBIAN_FRONTEND=noninteractive apt-get install -y -qq --no-install-recommends "${need[@]}" >>"$cache/apt.log" 2>&1 ||
      die "apt-get install ${need[*]} failed (see $cache/apt.log)"
  fi
}

# -- kernel and initrd --------------------------------------------------------------------
# A build lives in $cache/v$FORMAT-<kernel version>/ and is complete once it holds "ready".
find_build() {
  local d
  for d in "$cache"/v$FORMAT-*/; do
    [[ -f $d/ready ]] && build=${d%/}
  done
  [[ -n ${build:-} ]]
}

kernel_package() {
  local pkg
  pkg=$(apt-cache depends linux-image-amd64 2>/dev/null | awk '/Depends: linux-image-[0-9]/{print $2; exit}')
  if [[ -z $pkg ]]; then
    apt-get update -qq >>"$cache/apt.log" 2>&1 || die "apt-get update failed (see $cache/apt.log)"
    pkg=$(apt-cache depends linux-image-amd64 2>/dev/null | awk '/Depends: linux-image-[0-9]/{print $2; exit}')
  fi
  [[ -n $pkg ]] || die "apt knows no linux-image-amd64 kernel package (not a Debian/amd64 package source?)"
  echo "$pkg"
}

write_init() {    # the initrd's /init: busybox, load modules, mount the host root, switch to it
  cat >"$1" <<'EOF'
#!/bin/busybox sh
/bin/busybox --install -s /bin
export PATH=/bin
fail() { echo "vcan-vm init: $*"; poweroff -f; sleep 5; }
mount -t proc proc /proc
mount -t sysfs sysfs /sys
mount -t devtmpfs devtmpfs /dev
while read -r ko; do insmod "/modules/$ko" || echo "vcan-vm init: insmod $ko failed"; done </modules/order
job= cache=loose
for arg in $(cat /proc/cmdline); do
  case $arg in
    vcanvm.job=*) job=${arg#*=} ;;
    vcanvm.cache=*) cache=${arg#*=} ;;
  esac
done
[ -n "$job" ] || fail "no vcanvm.job= on the kernel command line"
mount -t 9p -o trans=virtio,version=9p2000.L,msize=512000,cache=$cache hostroot /newroot ||
  fail "cannot mount the host filesystem over 9p"
# the job directory (the command's output, exit code) through its own uncached channel, so the
# host sees every write at once whatever the root's cache mode
mount -t 9p -o trans=virtio,version=9p2000.L,msize=512000,cache=none job "/newroot$job" ||
  fail "cannot mount the job directory $job over 9p"
[ -f "/newroot$job/guest.sh" ] || fail "$job/guest.sh is not visible through 9p"
for d in proc sys dev; do mount --move /$d /newroot/$d; done
exec switch_root /newroot /bin/bash "$job/guest.sh" "$job"
EOF
  chmod 755 "$1"
}

build_image() {
  local pkg tmp kver busybox ko
  pkg=$(kernel_package)
  kver=${pkg#linux-image-}
  [[ -f $cache/v$FORMAT-$kver/ready ]] && { build=$cache/v$FORMAT-$kver; return; }
  echo "$prog: building the VM image from $pkg (first use, about a minute)" >&2
  rm -rf "$cache"/.build.*          # left by an interrupted build (we hold the lock: none is running)
  tmp=$(mktemp -d "$cache/.build.XXXXXX")
  (
    cd "$tmp"
    if ! apt-get download "$pkg" >download.log 2>&1; then     # stale package lists: refresh once
      apt-get update -qq >>download.log 2>&1 && apt-get download "$pkg" >>download.log 2>&1 ||
        die "apt-get download $pkg failed: $(tail -1 download.log)"
    fi
    dpkg-deb -x "$pkg"_*.deb root
    [[ -d root/lib/modules/$kver && -f root/boot/vmlinuz-$kver ]] || die "$pkg holds no kernel $kver"
    depmod -b root "$kver"
    mkdir -p initrd/{bin,modules,newroot,proc,sys,dev}
    busybox=$(dpkg-query -L busybox-static | grep -m1 '/bin/busybox$') || die "busybox-static installs no busybox"
    cp "$busybox" initrd/bin/busybox
    # the modules and what they depend on, in load order, once each
    modprobe -a -d root -S "$kver" --show-depends "${MODULES[@]}" | awk '$1 == "insmod" && !seen[$2]++ {print $2}' |
      while read -r ko; do
        case $ko in
          *.ko.xz) xz -dc "$ko" >"initrd/modules/$(basename "${ko%.xz}")"; ko=${ko%.xz} ;;
          *.ko.zst) zstd -qdc "$ko" >"initrd/modules/$(basename "${ko%.zst}")"; ko=${ko%.zst} ;;
          *) cp "$ko" initrd/modules/ ;;
        esac
        basename "$ko" >>initrd/modules/order
      done
    [[ -s initrd/modules/order ]] || die "no kernel modules resolved for ${MODULES[*]}"
    write_init initrd/init
    (cd initrd && find . | cpio -o -H newc --quiet | gzip -1) >initrd.gz
    mkdir out
    mv initrd.gz out/
    cp "root/boot/vmlinuz-$kver" out/vmlinuz
    echo "$pkg $(date -u +%FT%TZ)" >out/ready
  )
  rm -rf "$cache"/v*-*/             # builds of older formats or kernels (qemu has read its copy)
  mv "$tmp/out" "$cache/v$FORMAT-$kver"
  rm -rf "$tmp"
  build=$cache/v$FORMAT-$kver
}

mkdir -p "$cache" || die "cannot create the cache directory $cache"
exec 9>"$cache/.lock"
flock 9
install_packages
command -v qemu-system-x86_64 >/dev/null 2>&1 || die "qemu-system-x86_64 is not on PATH (install Debian's qemu-system-x86)"
build=
find_build || build_image
flock -u 9
exec 9>&-

# -- the job: a directory on the host filesystem that the guest reads and writes over 9p ----
tmpdir=${TMPDIR:-/tmp}
[[ $tmpdir =~ ^/[^[:space:]]*$ ]] || tmpdir=/tmp      # the path goes on the kernel command line
job=$(mktemp -d "$tmpdir/vcan-vm.XXXXXX")
qemu_pid=
cleanup() {
  [[ -n $qemu_pid ]] && kill "$qemu_pid" 2>/dev/null
  rm -rf "$job"
}
trap cleanup EXIT
trap 'exit 130' INT
trap 'exit 143' TERM

args=("$@")
declare -p args >"$job/args"
{
  for v in PATH HOME LANG LC_ALL TZ TERM USER LOGNAME TMPDIR VIRTUAL_ENV PYTHONPATH PYTHONUNBUFFERED \
           PYTHONDONTWRITEBYTECODE CI NUMBA_CPU_NAME NUMBA_CPU_FEATURES NUMBA_CACHE_DIR ${VCAN_VM_ENV:-}; do
    if [[ -v $v ]]; then declare -p "$v" | sed 's/^declare -[-a-zA-Z]* /declare -x /'; fi
  done
} >"$job/env"
: >"$job/out"; : >"$job/err"

vcan_up=$here/vcan-up.sh
declare -p prog cwd vcan_up >"$job/vars"
cat >"$job/guest.sh" <<'EOF'
# PID 1 of the VM, running on the host's root filesystem; $1 is the job directory
job=$1
source "$job/vars"
finish() {   # record the exit code, power off (sysrq o); should that fail, PID 1 exiting panics
  echo "$1" >"$job/rc.tmp" && mv "$job/rc.tmp" "$job/rc"
  sync
  echo o >/proc/sysrq-trigger
  sleep 10
  exit "$1"
}
mount -t tmpfs -o mode=755 tmpfs /run
mkdir -p /dev/pts /dev/shm
mount -t devpts -o gid=5,mode=620 devpts /dev/pts
mount -t tmpfs -o mode=1777 tmpfs /dev/shm
ip link set lo up
source "$job/env"
if ! msg=$("$vcan_up" vcan0 vcan1 2>&1); then
  echo "$prog: error: cannot set up vcan0 and vcan1 in the VM: $msg" >>"$job/err"
  finish 125
fi
if ! cd "$cwd"; then
  echo "$prog: error: cannot change to $cwd in the VM" >>"$job/err"
  finish 125
fi
source "$job/args"
if ! command -v "${args[0]}" >/dev/null; then
  echo "$prog: error: command not found in the VM: ${args[0]}" >>"$job/err"
  finish 127
fi
"${args[@]}" </dev/null >>"$job/out" 2>>"$job/err"
finish $?
EOF

case ${VCAN_VM_ACCEL:-tcg} in
  tcg) accel=(-accel tcg,thread=multi -cpu max) ;;
  kvm) accel=(-accel kvm -cpu host) ;;
  *) die "VCAN_VM_ACCEL must be tcg or kvm" 2 ;;
esac
if [[ $(id -u) -eq 0 ]]; then fsmodel=passthrough; else fsmodel=none; fi

# QEMU's 9p server closes (and later reopens by path) the host files of the guest's open fids
# once it holds more than about a third of its file-descriptor limit; an unlinked file (such as
# pytest's capture file) cannot be reopened, and the guest sees ENOENT. Give it room: the
# guest's Python processes (numba, scipy, asammdf imports, cache=loose) hold thousands of fids.
ulimit -n "$(ulimit -Hn)" 2>/dev/null || true
if [[ $(id -u) -eq 0 ]]; then ulimit -n 1048576 2>/dev/null || true; fi
timeout -k 10 "$timeout_s" qemu-system-x86_64 "${accel[@]}" -smp "$cpus" -m "$mem" \
  -nographic -no-reboot -nodefaults -serial "file:$job/console" \
  -kernel "$build/vmlinuz" -initrd "$build/initrd.gz" \
  -append "console=ttyS0 quiet loglevel=3 panic=-1 vcanvm.job=$job vcanvm.cache=$p9cache" \
  -device virtio-rng-pci \
  -fsdev "local,id=hostroot,path=/,security_model=$fsmodel,multidevs=remap" \
  -device virtio-9p-pci,fsdev=hostroot,mount_tag=hostroot \
  -fsdev "local,id=job,path=$job,security_model=$fsmodel" \
  -device virtio-9p-pci,fsdev=job,mount_tag=job \
  </dev/null >"$job/qemu.log" 2>&1 &
qemu_pid=$!
# stream the command's output while it runs; tail --pid ends after a last read once qemu exits
tail -c +1 -f --pid="$qemu_pid" "$job/out" &
tail_out=$!
tail -c +1 -f --pid="$qemu_pid" "$job/err" >&2 &
tail_err=$!
qemu_rc=0
wait "$qemu_pid" || qemu_rc=$?
qemu_pid=
wait "$tail_out" "$tail_err" 2>/dev/null || true

if [[ -f $job/rc ]]; then
  exit "$(<"$job/rc")"
fi
if ((qemu_rc == 124)); then
  echo "$prog: error: timed out after $timeout_s s (VCAN_VM_TIMEOUT)" >&2
  exit 124
fi
{
  echo "$prog: error: the VM did not run the command (qemu exit $qemu_rc); last console lines:"
  tail -n 15 "$job/console" "$job/qemu.log" 2>/dev/null || true
} >&2
exit 125
