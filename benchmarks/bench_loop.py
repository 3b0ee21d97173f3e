"""The CAN loop in real time on python-can's in-process virtual bus.

    python benchmarks/bench_loop.py [--duration 20] [--sensing realistic] [--log out.blf]
        [--dbc dbc/hydraulic_hil_2khz.dbc] [--cpu N | --all-cpus]

Runs the plant emulator (realtime, its own absolute-deadline clock) and the gateway in one
process on a virtual bus for ``--duration`` seconds at the DBC's 1 kHz, and prints the
gateway's loop figures and tracking error as a table and JSON, beside the same run in
``gateway simulate`` (no CAN) for reference. ``--dbc`` picks the contract, hence the
rate (``dbc/hydraulic_hil_2khz.dbc``: 2 kHz). Both nodes run on one CPU as ``gateway
demo`` runs them in-process (``--cpu N``, else ``realtime.choose_cpu``'s);
``--all-cpus`` leaves them where the kernel puts them, for the comparison.
"""

from __future__ import annotations

import argparse
import json
import os
import platform
import sys
import threading

import can

from hydraulic_hil_dbc import realtime
from gateway.session import open_traffic_log
from gateway.codec import GatewayCodec, load_dbc
from gateway.config import load_config
from gateway.node import GatewayNode, GatewayOptions
from gateway.simulate import load_plant_factory, simulate


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--duration", type=float, default=20.0)
    ap.add_argument("--sensing", default="realistic")
    ap.add_argument("--controller", default="diarc")
    ap.add_argument("--log", default=None, help="also log traffic (.blf, .asc, ...)")
    ap.add_argument("--dbc", default=None, help="DBC (default: the project's, 1 kHz)")
    ap.add_argument("--json")
    where = ap.add_mutually_exclusive_group()
    where.add_argument("--cpu", type=int, default=None, help="both nodes on CPU N")
    where.add_argument("--all-cpus", action="store_true",
                       help="both nodes wherever the kernel puts them")
    args = ap.parse_args()
    try:
        cpu = None if args.all_cpus else realtime.choose_cpu(args.cpu, os.sched_getaffinity(0))
    except realtime.RealtimeError as exc:
        ap.error(str(exc))
    if cpu is not None:  # the whole process, its threads to come with it (as demo)
        os.sched_setaffinity(0, {cpu})
    cfg = load_config()
    start = load_plant_factory("plant_emulator.node:start_in_thread")
    channel = f"bench-{os.getpid()}"
    plant_bus = can.Bus(interface="virtual", channel=channel)
    bus = can.Bus(interface="virtual", channel=channel)
    traffic = open_traffic_log(args.log)
    node = GatewayNode(bus, GatewayCodec(load_dbc(args.dbc)), cfg,
                       GatewayOptions(controller=args.controller, duration_s=args.duration),
                       traffic)
    thread, plant_stop, emulator = start(plant_bus, mode="realtime",
                                         duration_s=args.duration + 1.0, sensing=args.sensing,
                                         dbc=args.dbc)
    try:
        report = node.run(threading.Event())
    finally:
        if traffic is not None:
            traffic.stop()
        plant_stop.set()
        thread.join(timeout=10)
        bus.shutdown()
        plant_bus.shutdown()
    factory = load_plant_factory("plant_emulator.sensors:make_plant")
    sim = simulate(cfg, args.controller, factory(sensing=args.sensing, seed=0, params=None),
                   args.duration, args.sensing).summary()
    loop = report["loop"]
    doc = {
        "benchmark": "realtime CAN loop, in-process virtual bus",
        "machine": {"cpu": platform.processor() or platform.machine(), "cores": os.cpu_count(),
                    "python": platform.python_version()},
        "duration_s": args.duration, "sensing": args.sensing, "controller": args.controller,
        "cpus": sorted(os.sched_getaffinity(0)),
        "period_s": node.period_s,
        "logging": args.log,
        "cycles": loop["cycles"],
        "deadline_misses": loop["deadline_misses"],
        "deadline_miss_percent": 100.0 * loop["deadline_misses"] / max(loop["cycles"], 1),
        "latency_us": loop["latency_us"], "compute_us": loop["compute_us"],
        "period_us": loop["period_us"],
        "stale_events": loop["stale_events"], "safe_state_entries": loop["safe_state_entries"],
        "emulator_missed_periods": emulator.stats.missed_periods,
        "round_trip_us": emulator.stats.round_trip(),
        "max_abs_error_rad": report["tracking"]["max_abs_error_rad"],
        "report": report,
        "simulate_max_abs_error_rad": sim["tracking"]["max_abs_error_rad"],
    }
    doc["error_ratio_to_simulate"] = doc["max_abs_error_rad"] / doc["simulate_max_abs_error_rad"]
    print(f"cycles {doc['cycles']}, deadline misses {doc['deadline_misses']} "
          f"({doc['deadline_miss_percent']:.3f} %), safe-state entries "
          f"{doc['safe_state_entries']}")
    for key in ("latency_us", "compute_us", "period_us", "round_trip_us"):
        v = doc[key]
        if v.get("p50") is None:
            continue
        print(f"{key:13s} p50 {v['p50']:8.1f}  p99 {v['p99']:8.1f}  max {v['max']:9.1f}")
    print(f"max |e| {doc['max_abs_error_rad']:.3e} rad over CAN, "
          f"{doc['simulate_max_abs_error_rad']:.3e} rad in simulate "
          f"(ratio {doc['error_ratio_to_simulate']:.2f})")
    print(json.dumps(doc, indent=2))
    if args.json:
        with open(args.json, "w") as fh:
            json.dump(doc, fh, indent=2)
    sys.exit(0)


if __name__ == "__main__":
    main()
