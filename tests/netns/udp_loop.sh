#!/usr/bin/env bash
# The plant emulator and the gateway as two processes over python-can's udp_multicast,
# inside a network namespace made for them: only its loopback, so no multicast leaves.
#   bash tests/netns/udp_loop.sh OUT_DIR DURATION_S realtime|lockstep [gateway run args...]
# HIL_PLANT_ARGS: more arguments for plant-emulator run (word-split).
# HIL_FLOOD_HZ: a third node sends frames of an unknown ID at this rate (0: none).
# Writes OUT_DIR/report.json (the gateway's) and plant.json; with HIL_LOGS=1 (default)
# also traffic.blf (the gateway's log) and bus.log: the bus as a third listener sees it
# (python-can's can.logger). Exits with the gateway's status.
set -euo pipefail
if [ "${HIL_NETNS_INSIDE:-}" != 1 ]; then
  exec env HIL_NETNS_INSIDE=1 unshare --net bash "$0" "$@"
fi
if ip -o link show | grep -v ': lo:' | grep -q .; then
  echo "error: not in a network namespace of our own; refusing to send multicast" >&2
  exit 2
fi
set -m  # background jobs keep SIGINT (a script's would ignore it): stop them with it
ip link set lo up
ip link set lo multicast on
ip route add 224.0.0.0/4 dev lo
out=$1 duration=$2 mode=$3
shift 3
cd "$(dirname "$0")/../.."
PY=${PYTHON:-.venv/bin/python}
group=239.74.163.2
# The plant outlives the gateway's start-up (imports, numba's cache, the pre-flight
# check: 1-2 s); it is stopped as soon as the gateway is done.
plant_s=$("$PY" -c "print($duration + 4)")
logs=${HIL_LOGS:-1}
gateway_log=()
if [ "$logs" = 1 ]; then
  "$PY" -m can.logger -i udp_multicast -c "$group" -f "$out/bus.log" > "$out/logger.log" 2>&1 &
  logger=$!
  for _ in $(seq 50); do grep -q Connected "$out/logger.log" 2>/dev/null && break; sleep 0.1; done
  gateway_log=(--log "$out/traffic.blf")
fi
read -r -a plant_args <<< "${HIL_PLANT_ARGS:-}"  # e.g. HIL_PLANT_ARGS="--realtime --cpu 0"
"$PY" -m plant_emulator run -i udp_multicast -c "$group" --mode "$mode" --sensing dbc \
  --duration "$plant_s" --stats-json "$out/plant.json" "${plant_args[@]}" \
  > "$out/plant.log" 2>&1 &
plant=$!
flood=
if [ "${HIL_FLOOD_HZ:-0}" != 0 ] && [ "${HIL_FLOOD_HZ:-0}" != 0.0 ]; then
  # A third node: frames of an ID no DBC message has (0x7A5), at HIL_FLOOD_HZ per second.
  "$PY" - "$group" "$HIL_FLOOD_HZ" > "$out/flood.log" 2>&1 <<'EOF_FLOOD' &
import sys, time
import can
bus = can.Bus(interface="udp_multicast", channel=sys.argv[1])
period, t = 1.0 / float(sys.argv[2]), time.perf_counter()
msg = can.Message(arbitration_id=0x7A5, data=bytes(8), is_extended_id=False)
try:
    while True:
        t += period
        bus.send(msg)
        d = t - time.perf_counter()
        if d > 0:
            time.sleep(d)
except KeyboardInterrupt:
    pass
EOF_FLOOD
  flood=$!
fi
arm=(--arm)
[ "$mode" = lockstep ] && arm+=(--preflight 0)  # a lockstep plant waits for the gateway
rc=0
"$PY" -m gateway run -i udp_multicast -c "$group" --duration "$duration" "${arm[@]}" \
  "${gateway_log[@]}" --report "$out/report.json" "$@" > "$out/gateway.log" 2>&1 || rc=$?
kill -INT "$plant" 2>/dev/null || true
wait "$plant" || true
if [ -n "$flood" ]; then
  kill -INT "$flood" 2>/dev/null || true
  wait "$flood" || true
fi
if [ "$logs" = 1 ]; then
  sleep 0.2
  kill -INT "$logger" 2>/dev/null || true
  wait "$logger" || true
fi
exit $rc
