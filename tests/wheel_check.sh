#!/usr/bin/env bash
# Build the wheel, install it in a fresh virtual environment and run the console scripts
# from a folder outside the checkout: what a deployment to a machine's controller does.
#   bash tests/wheel_check.sh
set -euo pipefail
cd "$(dirname "$0")/.."
PY=${PYTHON:-python3}
work=$(mktemp -d)
trap 'rm -rf "$work"' EXIT
"$PY" -m pip wheel --quiet --no-deps --wheel-dir "$work/dist" . 2>&1 | grep -v -i warn || true
"$PY" -m venv "$work/venv"
"$work/venv/bin/python" -m pip install --quiet "$work"/dist/hydraulic_hil-*.whl
cd "$work"
"$work/venv/bin/gateway" check --help >/dev/null
"$work/venv/bin/plant-emulator" --help >/dev/null
"$work/venv/bin/gateway" simulate --duration 2 --plant-params realistic --json sim.json
"$work/venv/bin/gateway" demo --duration 2 --mode lockstep --out demo
test -s demo/report.json && test -s demo/traffic.blf && test -s sim.json
echo "wheel check: passed (built, installed in a fresh venv, run from $work)"
