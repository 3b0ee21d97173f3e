"""Wall time of a 20 s closed-loop simulation (controller at 1 kHz, plant RK4 at 10 kHz).

    python benchmarks/bench_simulate.py [--repeat 5] [--json out.json]

Prints a table and a JSON document. The first run also loads (or compiles) the numba
kernels; it is reported separately and not counted in the statistics.
"""

from __future__ import annotations

import argparse
import json
import os
import platform
import statistics
import time

from gateway.config import load_config
from gateway.simulate import load_plant_factory, simulate


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--repeat", type=int, default=5)
    ap.add_argument("--duration", type=float, default=20.0)
    ap.add_argument("--json")
    args = ap.parse_args()
    cfg = load_config()
    factory = load_plant_factory("plant_emulator.sensors:make_plant")
    t0 = time.perf_counter()
    factory(sensing="ideal", seed=0)
    first_load_s = time.perf_counter() - t0
    results = {}
    for controller in ("diarc", "darc"):
        for sensing in ("ideal", "realistic"):
            walls = []
            for _ in range(args.repeat):
                run = simulate(cfg, controller, factory(sensing=sensing, seed=0), args.duration,
                               sensing)
                walls.append(run.wall_time_s)
            results[f"{controller}/{sensing}"] = {
                "median_s": statistics.median(walls), "min_s": min(walls), "max_s": max(walls),
                "real_time_factor": args.duration / statistics.median(walls),
                "max_abs_error_rad": run.summary()["tracking"]["max_abs_error_rad"],
            }
    doc = {"benchmark": "closed-loop simulation", "duration_s": args.duration,
           "repeat": args.repeat, "plant_first_load_s": first_load_s,
           "machine": {"cpu": platform.processor() or platform.machine(),
                       "cores": os.cpu_count(), "python": platform.python_version()},
           "results": results}
    print(f"{'run':18s} {'median s':>9s} {'min s':>7s} {'max s':>7s} {'x real time':>11s}")
    for k, v in results.items():
        print(f"{k:18s} {v['median_s']:9.3f} {v['min_s']:7.3f} {v['max_s']:7.3f} "
              f"{v['real_time_factor']:11.1f}")
    print(json.dumps(doc, indent=2))
    if args.json:
        with open(args.json, "w") as fh:
            json.dump(doc, fh, indent=2)


if __name__ == "__main__":
    main()
