#!/usr/bin/env bash
# Inside the virtual machine: module autoload does not work there, so load by hand.
set -euo pipefail
cd "$(dirname "$0")/../.."
for m in can can_raw can_bcm vcan can-j1939; do modprobe "$m"; done
# Python's standard library and packages from the image run_vcan.sh made (see there).
# virtme-ng gives it as a virtio disk (vda here) or a SCSI one, whose scan is not instant.
modprobe -a ext4 virtio_scsi sd_mod
for _ in $(seq 50); do blkid -L hil-python >/dev/null 2>&1 && break; sleep 0.2; done
mkdir -p /run/hil-python
mount -o ro LABEL=hil-python /run/hil-python
mount --bind /run/hil-python/stdlib "$HIL_VM_STDLIB"
mount --bind /run/hil-python/site "$HIL_VM_SITE"
ip link add dev vcan0 type vcan
ip link set up vcan0
export HIL_IN_VM=1
export NUMBA_CPU_NAME=generic  # the kernels run_vcan.sh compiled and cached (see there)
# Only the test files that hold vcan tests: collecting the whole suite under TCG (every
# module's imports, emulated) took minutes.
mapfile -t files < <(grep -l "pytest.mark.vcan" tests/test_*.py)
exec .venv/bin/python -m pytest -m vcan -p no:cacheprovider --durations=0 "${files[@]}" "$@"
