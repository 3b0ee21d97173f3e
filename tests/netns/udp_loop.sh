#!/usr/bin/env bash
# The plant emulator and the gateway as two processes over python-can's udp_multicast,
# inside a network namespace made for them: only its loopback, so no multicast leaves.
#   bash tests/netns/udp_loop.sh OUT_DIR DURATION_S realtime|lockstep [gateway run args...]
# Writes OUT_DIR/traffic.blf, report.json (the gateway's) and plant.json; exits with the
# gateway's status.
set -euo pipefail
if [ "${HIL_NETNS_INSIDE:-}" != 1 ]; then
  exec env HIL_NETNS_INSIDE=1 unshare --net bash "$0" "$@"
fi
if ip -o link show | grep -v ': lo:' | grep -q .; then
  echo "error: not in a network namespace of our own; refusing to send multicast" >&2
  exit 2
fi
ip link set lo up
ip link set lo multicast on
ip route add 224.0.0.0/4 dev lo
out=$1 duration=$2 mode=$3
shift 3
cd "$(dirname "$0")/../.."
PY=${PYTHON:-.venv/bin/python}
group=239.74.163.2
plant_s=$("$PY" -c "print($duration + 1)")
"$PY" -m plant_emulator run -i udp_multicast -c "$group" --mode "$mode" --sensing dbc \
  --duration "$plant_s" --stats-json "$out/plant.json" > "$out/plant.log" 2>&1 &
plant=$!
rc=0
"$PY" -m gateway run -i udp_multicast -c "$group" --duration "$duration" \
  --log "$out/traffic.blf" --report "$out/report.json" "$@" > "$out/gateway.log" 2>&1 || rc=$?
kill -INT "$plant" 2>/dev/null || true
wait "$plant" || true
exit $rc
