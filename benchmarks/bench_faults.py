"""Every fault class against the gateway, in simulated time: the README's fault table.

    python benchmarks/bench_faults.py [--json out.json] [--seeds 5]

For each fault (injected over 3.0-3.5 s of a 5 s DIARC run against the default plant,
DBC sensing) it prints after how many cycles the gateway reacted, how, and how many
cycles after the fault cleared it was back in control; then DIARC's tracking with 20 %
of the sensor frames dropped at random, against the same run without drops, for
several seeds.
"""

from __future__ import annotations

import argparse
import json
import math
import sys
import time
from pathlib import Path

sys.path.insert(0, str(Path(__file__).resolve().parents[1] / "tests"))

from simrig import SimRig  # noqa: E402

from plant_emulator.faults import Fault  # noqa: E402

T0, T1, T = 3.0, 3.5, 1e-3

CASES = [
    ("silence of Encoder+Pressures", Fault("silence", "sensors", T0, T1)),
    ("silence of the whole node", Fault("silence", "all", T0, T1)),
    ("silence of ValveStatus", Fault("silence", "ValveStatus", T0, T1)),
    ("Encoder delayed 1 period", Fault("delay", "Encoder", T0, T1, value=1)),
    ("duplicated sensor frames", Fault("duplicate", "sensors", T0, T1)),
    ("reordered sensor frames (30 %)", Fault("reorder", "sensors", T0, T1, rate=0.3)),
    ("corrupt Encoder data (30 %)", Fault("corrupt", "Encoder", T0, T1, rate=0.3)),
    ("bad CRC on every Encoder frame", Fault("bad_crc", "Encoder", T0, T1)),
    ("frozen alive counter", Fault("freeze_counter", "sensors", T0, T1)),
    ("skipping alive counter (x4)", Fault("skip_counter", "sensors", T0, T1, count=4)),
    ("stuck encoder", Fault("stuck", "angle", T0, T1)),
    ("stuck pressure P1", Fault("stuck", "pressure_a", T0, T1)),
    ("encoder offset +0.05 rad", Fault("offset", "angle", T0, T1, value=0.05)),
    ("encoder noise burst 0.01 rad", Fault("noise", "angle", T0, T1, value=0.01)),
    ("P1 out of range (20 MPa)", Fault("out_of_range", "pressure_a", T0, T1, value=2e7)),
    ("stuck spool at +2 V", Fault("stuck_spool", "", T0, T1, value=2.0)),
    ("valve ignores commands 0.1 s", Fault("ignore_commands", "", T0, T0 + 0.1)),
    ("valve ignores commands 0.5 s", Fault("ignore_commands", "", T0, T1)),
    ("supply drops to 5 MPa", Fault("supply_drop", "", T0, T1, value=5e6)),
    ("supply drops to 3 MPa", Fault("supply_drop", "", T0, T1, value=3e6)),
    ("foreign frames from the node", Fault("unknown_frame", "", T0, T1, rate=0.5)),
]


def _cycles(t_s: float | None, since_s: float) -> int | None:
    return None if t_s is None else int(round((t_s - since_s) / T))


def one(name: str, fault: Fault, ref_error: float) -> dict:
    rig = SimRig((fault,)).run(5.0)
    rig.close()
    report = rig.report()
    loop = report["loop"]
    safe_at = rig.first("safe", T0)
    reaction = "safe state" if safe_at is not None and safe_at < T1 + 0.1 else "none"
    if loop["supply_low_events"] and reaction == "none":
        reaction = "degraded"
    if report["error"]:
        reaction += ", then stop with an error"
    back = rig.first("run", fault.end_s) if reaction.startswith("safe") else None
    shown = {k: v for k, v in loop.items() if isinstance(v, int) and v and k not in (
        "cycles", "deadline_misses")}
    shown.update({f"implausible_{k}": v for k, v in loop["implausible_samples"].items() if v})
    err = report["tracking"]["max_abs_error_rad"]
    return {"fault": name, "kind": fault.kind, "target": fault.target,
            "detected_after_cycles": _cycles(safe_at, T0) if safe_at else None,
            "reaction": reaction,
            "back_in_control_after_cycles": _cycles(back, fault.end_s),
            "error": report["error"], "max_abs_error_rad": err,
            "error_ratio": err / ref_error, "late_commands": rig.emulator.stats.late_commands,
            "counts": shown, "injected": dict(rig.emulator.faults.injected)}


def drops(seeds: int) -> list[dict]:
    out = []
    for seed in range(seeds):
        ref = SimRig(seed=seed).run(20.0)
        ref.close()
        rig = SimRig((Fault("drop", "sensors", 0.0, rate=0.2),), seed=seed).run(20.0)
        rig.close()
        e0 = ref.report()["tracking"]["max_abs_error_rad"]
        r = rig.report()
        e1 = r["tracking"]["max_abs_error_rad"]
        out.append({"seed": seed, "undisturbed_rad": e0, "dropped_20pct_rad": e1,
                     "ratio": e1 / e0, "samples_lost": r["loop"]["samples_lost"],
                     "safe_state_entries": r["loop"]["safe_state_entries"],
                     "late_commands": rig.emulator.stats.late_commands})
    return out


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--json", help="write the results here")
    ap.add_argument("--seeds", type=int, default=5, help="seeds for the 20 %% drop run")
    args = ap.parse_args()
    t = time.perf_counter()
    ref = SimRig().run(5.0)
    ref.close()
    ref_error = ref.report()["tracking"]["max_abs_error_rad"]
    rows = []
    print(f"{'fault (3.0-3.5 s)':32s} {'detect':>6s} {'reaction':28s} {'back':>5s} "
          f"{'max|e| x':>8s}  counts")
    for name, fault in CASES:
        r = one(name, fault, ref_error)
        rows.append(r)
        d = "-" if r["detected_after_cycles"] is None else str(r["detected_after_cycles"])
        b = "-" if r["back_in_control_after_cycles"] is None else str(
            r["back_in_control_after_cycles"])
        counts = ", ".join(f"{k} {v}" for k, v in r["counts"].items())
        print(f"{name:32s} {d:>6s} {r['reaction']:28s} {b:>5s} {r['error_ratio']:8.1f}  {counts}")
    print(f"\nundisturbed max |e| = {ref_error:.3e} rad (5 s)")
    print("\n20 % of sensor frames dropped at random, 20 s, DIARC:")
    dr = drops(args.seeds)
    for d in dr:
        print(f"  seed {d['seed']}: {d['dropped_20pct_rad']:.3e} rad vs {d['undisturbed_rad']:.3e}"
              f" = {d['ratio']:.2f}x, {d['samples_lost']} samples lost, "
              f"{d['safe_state_entries']} safe states, {d['late_commands']} late commands")
    worst = max(d["ratio"] for d in dr)
    print(f"  worst ratio {worst:.2f} (limit 3)")
    print(f"\n{time.perf_counter() - t:.0f} s")
    if args.json:
        Path(args.json).write_text(json.dumps({"faults": rows, "drop_20pct": dr,
                                               "undisturbed_5s_rad": ref_error}, indent=2,
                                              default=lambda x: None if isinstance(x, float)
                                              and math.isnan(x) else x) + "\n")


if __name__ == "__main__":
    main()
