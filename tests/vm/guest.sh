#!/usr/bin/env bash
# Inside the virtual machine: module autoload does not work there, so load by hand.
set -euo pipefail
cd "$(dirname "$0")/../.."
for m in can can_raw can_bcm vcan; do modprobe "$m"; done
ip link add dev vcan0 type vcan
ip link set up vcan0
export HIL_IN_VM=1
export NUMBA_CPU_NAME=generic  # the kernels run_vcan.sh compiled and cached (see there)
# python-can imports asammdf (MF4, a test extra) and with it pandas at `import can`: on
# this machine 60 % of the gateway's start-up and 75 % of the emulator's, which under
# TCG is tens of seconds a process. No vcan test reads or writes MF4: hidden here.
hidden=$(mktemp -d)
mkdir "$hidden/asammdf"
echo 'raise ImportError("asammdf is hidden in the vcan VM (tests/vm/guest.sh)")' \
  > "$hidden/asammdf/__init__.py"
export PYTHONPATH="$hidden${PYTHONPATH:+:$PYTHONPATH}"
# Only the test files that hold vcan tests: collecting the whole suite under TCG (every
# module's imports, emulated) took minutes.
mapfile -t files < <(grep -l "pytest.mark.vcan" tests/test_*.py)
exec .venv/bin/python -m pytest -m vcan -p no:cacheprovider "${files[@]}" "$@"
