#!/usr/bin/env bash
# Run the tests marked `vcan` on real SocketCAN.
#
# Where vcan0 exists they run directly. Where the kernel has no CAN (these build
# machines), they run inside a virtual machine: virtme-ng boots Debian's kernel under
# QEMU (TCG; KVM hangs the guest here) with this machine's filesystem shared, loads
# can_raw, can_bcm and vcan, brings up vcan0 and runs pytest there. The exit status is
# pytest's. Extra arguments go to pytest.
set -euo pipefail
cd "$(dirname "$0")/../.."
repo=$PWD
py=$repo/.venv/bin/python

if [ -e /sys/class/net/vcan0 ]; then
  exec "$py" -m pytest -m vcan "$@"
fi

need=()
command -v qemu-system-x86_64 >/dev/null || need+=(qemu-system-x86)
ls /boot/vmlinuz-* >/dev/null 2>&1 || need+=(linux-image-amd64)
command -v candump >/dev/null || need+=(can-utils)
[ -x /bin/busybox ] || need+=(busybox-static)
command -v mke2fs >/dev/null || need+=(e2fsprogs)
if [ ${#need[@]} -gt 0 ]; then
  echo "installing ${need[*]} (Debian packages) for the vcan virtual machine"
  apt-get update -qq
  DEBIAN_FRONTEND=noninteractive apt-get install -y -qq "${need[@]}" >/dev/null
fi
"$py" -m pip install --quiet virtme-ng
# numba compiles its kernels for the CPU it runs on, and QEMU's emulated CPU is not this
# one: the guest would compile every kernel again, under emulation (minutes). Both sides
# compile for a generic x86-64 instead (guest.sh sets the same) and share numba's cache,
# filled here by a short closed loop and its analysis.
warm=$(mktemp -d)
NUMBA_CPU_NAME=generic "$py" -m gateway demo --duration 2 --mode lockstep --out "$warm" \
  >/dev/null
NUMBA_CPU_NAME=generic "$py" -m gateway analyze "$warm/traffic.blf" --json "$warm/a.json" \
  >/dev/null
rm -rf "$warm"
# The guest sees this machine's files over 9p, uncached: every stat and read of an import
# is a round trip to QEMU, and a process start (numpy, scipy, numba, python-can) took
# 80-180 s there. Python's standard library and the venv's packages go in a read-only
# ext4 image instead, on a virtio disk the guest caches (guest.sh mounts them over the
# same paths): 35 s. asammdf stays out: python-can imports it, and pandas with it, at
# every start when it is there (1 s here, half a minute under TCG), and no vcan test
# writes .mf4.
stage=$(mktemp -d)
image=$(mktemp -u --suffix=.ext4)
trap 'rm -rf "$stage" "$image"' EXIT
stdlib=$("$py" -c 'import sysconfig; print(sysconfig.get_path("stdlib"))')
site=$("$py" -c 'import sysconfig; print(sysconfig.get_path("purelib"))')
cp -a "$stdlib" "$stage/stdlib"
cp -a "$site" "$stage/site"
rm -rf "$stage"/site/asammdf "$stage"/site/asammdf-*.dist-info
mke2fs -q -t ext4 -L hil-python -N "$(( $(find "$stage" | wc -l) * 3 / 2 ))" -d "$stage" \
  "$image" "$(( $(du -sm "$stage" | cut -f1) * 5 / 4 + 64 ))M"
rm -rf "$stage"
kernel=$(ls -1 /boot/vmlinuz-* | sort -V | tail -n 1)
echo "booting $kernel under QEMU (TCG) for the vcan tests"
# Through a pipe: something in the VM start-up reopens stdout/stderr by path, which
# truncates a log file they point at and loses what was printed before.
PATH="$repo/.venv/bin:$PATH" vng -r "$kernel" --disable-kvm --force-9p --user root \
  --cpus 2 --memory 3G --disk "$image" --rwdir "$repo" \
  -- env HIL_VM_STDLIB="$stdlib" HIL_VM_SITE="$site" bash "$repo/tests/vm/guest.sh" "$@" 2>&1 | cat
