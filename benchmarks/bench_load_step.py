"""A load step mid-move over many seeds: how large, how long, and whether anything hit a
bound (the figures of the real-machine issue that a sweep's table does not hold).

    python benchmarks/bench_load_step.py [--seeds 10] [--jobs 2] [--json out.json]

The default plant under the default configuration, DIARC, the scenario
``gateway/sweeps/load_step.scenario.toml`` (d1 5 -> 15 N m at 7 s); ideal sensing once,
realistic sensing with seeds 0 .. n-1. Per run: max |e| after the step, how long after
the step the error was last above 1e-4 rad, samples with an estimate at a bound, samples
with the command at +-10 V, and the changes the estimator saw. Prints the median and the
worst per sensing, and JSON.
"""

from __future__ import annotations

import argparse
import json
from concurrent.futures import ProcessPoolExecutor
from pathlib import Path

import numpy as np

from gateway.config import load_config
from gateway.simulate import DEFAULT_PLANT, load_plant_factory, make_plant, simulate

SCENARIO = Path(__file__).resolve().parents[1] / "gateway" / "sweeps" / "load_step.scenario.toml"
STEP_S = 7.0
BACK_RAD = 1e-4


def one(job: tuple[str, int]) -> dict:
    sensing, seed = job
    cfg = load_config()
    plant = make_plant(load_plant_factory(DEFAULT_PLANT), sensing, seed, None, str(SCENARIO))
    res = simulate(cfg, "diarc", plant, 20.0, sensing)
    t, e, th = res.trace.t_s, np.abs(res.error_rad), res.trace.theta
    after = t >= STEP_S
    above = np.nonzero(after & (e > BACK_RAD))[0]
    lo, hi = np.array(cfg.estimator.theta_min), np.array(cfg.estimator.theta_max)
    return {"sensing": sensing, "seed": seed,
            "max_abs_error_after_step_rad": float(e[after].max()),
            "back_below_1e-4_after_s": float(t[above[-1]] - STEP_S) if len(above) else 0.0,
            "samples_with_an_estimate_at_a_bound":
                int(((th[after] <= lo) | (th[after] >= hi)).any(axis=1).sum()),
            "samples_at_10_v": int((np.abs(res.trace.command_v) >= 9.99).sum()),
            "changes_detected": res.changes_detected}


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--seeds", type=int, default=10)
    ap.add_argument("--jobs", type=int, default=2)
    ap.add_argument("--json")
    args = ap.parse_args()
    jobs = [("ideal", 0)] + [("realistic", s) for s in range(args.seeds)]
    with ProcessPoolExecutor(max_workers=args.jobs) as pool:
        rows = list(pool.map(one, jobs))
    print(f"{'sensing':10s} {'n':>3s} {'max|e| after step med/worst (rad)':>36s} "
          f"{'back < 1e-4 after med/worst (s)':>33s} {'at bound':>9s} {'at 10 V':>8s} "
          f"{'changes':>8s}")
    for sensing in ("ideal", "realistic"):
        rr = [r for r in rows if r["sensing"] == sensing]
        m = [r["max_abs_error_after_step_rad"] for r in rr]
        b = [r["back_below_1e-4_after_s"] for r in rr]
        print(f"{sensing:10s} {len(rr):3d} {np.median(m):17.3e} / {max(m):.3e} "
              f"{np.median(b):21.2f} / {max(b):.2f} "
              f"{sum(r['samples_with_an_estimate_at_a_bound'] for r in rr):9d} "
              f"{sum(r['samples_at_10_v'] for r in rr):8d} "
              f"{sorted({r['changes_detected'] for r in rr})!s:>8s}")
    if args.json:
        Path(args.json).write_text(json.dumps(rows, indent=2) + "\n")


if __name__ == "__main__":
    main()
