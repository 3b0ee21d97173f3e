#!/usr/bin/env bash
# Set up everything from nothing and run the whole test suite.
#   bash tests/run.sh [pytest args...]
set -euo pipefail
cd "$(dirname "$0")/.."
PY=${PYTHON:-python3}
if [ ! -x .venv/bin/python ]; then
  "$PY" -m venv .venv
fi
.venv/bin/python -m pip install --quiet --upgrade pip
.venv/bin/python -m pip install --quiet -e '.[test,docs]'
# Unit, closed-loop and in-process CAN tests here; the SocketCAN (vcan) tests inside a VM.
.venv/bin/python -m pytest -m "not vcan" "$@"
# The documentation site builds without a warning (mkdocs.yml; into a temporary folder).
docs_site=$(mktemp -d)
NO_MKDOCS_2_WARNING=1 .venv/bin/python -m mkdocs build --strict --quiet --site-dir "$docs_site"
rm -rf "$docs_site"
# The wheel, installed in a fresh venv and run from outside the checkout.
PYTHON=.venv/bin/python bash tests/wheel_check.sh
bash tests/vm/run_vcan.sh "$@"
