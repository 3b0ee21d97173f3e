"""``gateway sweep``: one sweep in this process and on a local Dask cluster, same table.

    python benchmarks/bench_sweep.py [--points 200] [--duration 20] [--workers 2] \
        [--jobs 0] [--json out.json]

The sweep: DIARC and DARC, realistic sensing, one seed, ``points / 2`` random draws over
the gateway's loop gains and observer bandwidth and (where the plant factory takes
overrides) the payload and the spool's natural frequency of the realistic plant. It runs
with ``jobs=1`` (after a warm-up in this process), then on a ``LocalCluster`` of
``--workers`` worker processes, one thread each (the cluster's start is not timed; the
workers' first imports and numba cache loads are), and optionally (``--jobs N``) in a
process pool. The rows and tables must be identical (exit 1 if not). Prints the wall
times, points per second and speed-ups.
"""

from __future__ import annotations

import argparse
import json
import os
import platform
import sys
from pathlib import Path

from gateway.simulate import DEFAULT_PLANT, load_plant_factory
from gateway.sweep import factory_accepts, run_sweep, spec_from_dict, table


def bench_spec(points: int, duration_s: float) -> dict:
    """The benchmark's spec as a TOML document (dict)."""
    if points < 2 or points % 2:
        raise SystemExit(f"--points must be an even number >= 2, got {points}")
    random: dict = {"n": points // 2, "seed": 1,
                    "config.diarc.k1": [30.0, 50.0],
                    "config.observer.bandwidth_hz": [25.0, 60.0]}
    if factory_accepts(load_plant_factory(DEFAULT_PLANT), "overrides"):
        random["plant.boom.tip_mass_kg"] = [0.3, 1.2]
        random["plant.valve.spool_natural_frequency_hz"] = [60.0, 120.0]
    return {"sweep": {"duration_s": duration_s, "controllers": ["diarc", "darc"],
                      "sensing": ["realistic"], "seeds": 1, "plant_params": "realistic"},
            "random": random}


def main() -> int:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--points", type=int, default=200, help="points (even; default 200)")
    ap.add_argument("--duration", type=float, default=20.0,
                    help="simulated seconds per point (default 20)")
    ap.add_argument("--workers", type=int, default=2, help="Dask workers (default 2)")
    ap.add_argument("--jobs", type=int, default=0,
                    help="also time a process pool of this many (default 0: not)")
    ap.add_argument("--json", help="write the timings as JSON to this file")
    args = ap.parse_args()
    from dask.distributed import LocalCluster

    doc = bench_spec(args.points, args.duration)
    spec = spec_from_dict(doc, "bench_sweep")
    print(f"{args.points} points of {args.duration:g} s, keys {', '.join(spec.keys)}; "
          f"{os.cpu_count()} CPUs, {platform.processor() or platform.machine()}",
          file=sys.stderr)
    walls: dict[str, float] = {}
    run_sweep(spec_from_dict(bench_spec(2, 0.1), "warm-up"))  # imports, numba cache here
    serial = run_sweep(spec)
    walls["jobs=1"] = serial.wall_s
    print(f"jobs=1: {serial.wall_s:.2f} s", file=sys.stderr)
    tables = {"jobs=1": table(serial)}
    with LocalCluster(n_workers=args.workers, threads_per_worker=1, processes=True,
                      dashboard_address=None) as cluster:
        on_dask = run_sweep(spec, scheduler=cluster.scheduler_address)
    name = f"dask {args.workers} workers"
    walls[name], tables[name] = on_dask.wall_s, table(on_dask)
    same = {name: on_dask.rows == serial.rows}
    if args.jobs > 0:
        pool = run_sweep(spec, jobs=args.jobs)
        name = f"jobs={args.jobs}"
        walls[name], tables[name] = pool.wall_s, table(pool)
        same[name] = pool.rows == serial.rows
    print(tables["jobs=1"])
    print()
    identical = all(t == tables["jobs=1"] for t in tables.values()) and all(same.values())
    print(f"{'run':20s} {'wall s':>8s} {'points/s':>9s} {'speed-up':>9s}")
    for name, wall in walls.items():
        print(f"{name:20s} {wall:8.2f} {args.points / wall:9.2f} "
              f"{walls['jobs=1'] / wall:8.2f}x")
    failed = len(serial.failed)
    print(f"tables identical: {identical}; {failed} of {args.points} points failed")
    if args.json:
        Path(args.json).parent.mkdir(parents=True, exist_ok=True)
        Path(args.json).write_text(json.dumps(
            {"points": args.points, "duration_s": args.duration, "workers": args.workers,
             "cpus": os.cpu_count(), "wall_s": walls, "identical": identical,
             "failed": failed}, indent=2) + "\n")
    return 0 if identical else 1


if __name__ == "__main__":
    sys.exit(main())
