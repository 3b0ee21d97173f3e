"""``gateway analyze``: speed on a long log, accuracy over seeds, and log formats.

    python benchmarks/bench_analyze.py [--minutes 10] [--log out/bench_10min.blf] [--json out.json]
    python benchmarks/bench_analyze.py --accuracy [--seeds 5]
    python benchmarks/bench_analyze.py --formats

Speed: a log of 10 minutes of the 1 kHz loop is recorded once (the gateway against the
emulator in simulated time, logged by the gateway as on a rig; about 3.3 frames per
period, 2 million for 10 minutes) and kept for later runs; prints the frames, the wall
time of each phase (read, rebuild, replay and fit) and the throughput.

Accuracy: 60 s runs with DBC (noise-free) and realistic sensing, one per seed: each
batch estimate's error and whether the true value lies inside its 95 % uncertainty.

Formats: one 60 s run converted to every format python-can writes; the estimates from
each against those from the BLF, and the time each takes.
"""

from __future__ import annotations

import argparse
import json
import sys
import tempfile
import time
from pathlib import Path

sys.path.insert(0, str(Path(__file__).resolve().parents[1] / "tests"))

import can  # noqa: E402
from simrig import SimRig  # noqa: E402

from gateway.analysis import analyze_log, analyze_run  # noqa: E402
from gateway.codec import GatewayCodec, load_dbc  # noqa: E402
from gateway.config import load_config  # noqa: E402
from gateway.recording import build_runs, read_frames  # noqa: E402


def record(path: Path, minutes: float) -> None:
    path.parent.mkdir(parents=True, exist_ok=True)
    tmp = path.with_name(path.stem + ".part" + path.suffix)
    start = time.perf_counter()
    with can.Logger(str(tmp)) as log:
        rig = SimRig(sensing="dbc", traffic_log=log)
        periods = int(round(minutes * 60 / rig.period_s))
        for k in range(periods):
            rig.step()
            if k % 60000 == 0:
                print(f"  recording: {k * rig.period_s:5.0f} s of {minutes * 60:.0f} s",
                      file=sys.stderr)
        rig.close()
    tmp.rename(path)
    print(f"recorded {path} in {time.perf_counter() - start:.0f} s", file=sys.stderr)


NAMES = ("I", "f", "Bf", "inv_beta")


def record_run(path: Path, duration_s: float, sensing: str, seed: int) -> None:
    with can.Logger(str(path)) as log:
        rig = SimRig(sensing=sensing, seed=seed, traffic_log=log)
        rig.run(duration_s)
        rig.close()


def accuracy(seeds: int) -> dict:
    out = {}
    with tempfile.TemporaryDirectory() as d:
        for sensing in ("dbc", "realistic"):
            rows = []
            for seed in range(seeds):
                path = Path(d) / f"{sensing}-{seed}.blf"
                record_run(path, 60.0, sensing, seed)
                res = analyze_log(str(path))
                params = {p["name"]: p for p in res.analyses[0].summary()["parameters"]}
                row = {n: (params[n]["batch_error_rel"], params[n]["true_within_uncertainty"],
                           params[n]["uncertainty_95"] / params[n]["true"]) for n in NAMES}
                rows.append(row)
                print(f"{sensing:9s} seed {seed}: " + "  ".join(
                    f"{n} {100 * e:+.2f} % (±{100 * u:.2f} %{', inside' if ok else ', OUTSIDE'})"
                    for n, (e, ok, u) in row.items()), flush=True)
            out[sensing] = rows
    return out


def formats() -> dict:
    out = {}
    with tempfile.TemporaryDirectory() as d:
        src = Path(d) / "run.blf"
        record_run(src, 60.0, "dbc", 0)
        base = None
        for suffix in (".blf", ".asc", ".log", ".mf4", ".csv", ".trc", ".log.gz"):
            dst = Path(d) / f"run{suffix}"
            if suffix != ".blf":
                with can.LogReader(str(src)) as r, can.Logger(str(dst)) as w:
                    for m in r:
                        w(m)
            start = time.perf_counter()
            res = analyze_log(str(dst))
            wall = time.perf_counter() - start
            s = res.analyses[0].summary()
            batch = [p["batch"] for p in s["parameters"]]
            base = base or batch
            diff = max(abs(a - b) / max(abs(b), 1e-300) for a, b in zip(batch, base))
            out[suffix] = {"wall_s": wall, "max_rel_difference_to_blf": diff,
                           "online_reproduced": s["online"]["reproduced"],
                           "size_mb": dst.stat().st_size / 1e6}
            print(f"{suffix:8s} {dst.stat().st_size / 1e6:6.1f} MB  analysed in {wall:5.1f} s  "
                  f"estimates differ from the BLF's by {diff:.1e} (relative)  online "
                  f"{'reproduced' if s['online']['reproduced'] else 'NOT reproduced'}",
                  flush=True)
    return out


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--minutes", type=float, default=10.0)
    ap.add_argument("--log", default=None, help="log to analyse (recorded if missing)")
    ap.add_argument("--json", help="write the figures as JSON")
    ap.add_argument("--accuracy", action="store_true", help="accuracy over seeds instead")
    ap.add_argument("--seeds", type=int, default=5)
    ap.add_argument("--formats", action="store_true", help="every log format instead")
    args = ap.parse_args()
    if args.accuracy or args.formats:
        doc = accuracy(args.seeds) if args.accuracy else formats()
        if args.json:
            Path(args.json).write_text(json.dumps(doc, indent=2))
        return
    path = Path(args.log or f"out/bench_{args.minutes:g}min.blf")
    if not path.exists():
        record(path, args.minutes)
    cfg, codec = load_config(), GatewayCodec(load_dbc())
    t0 = time.perf_counter()
    frames = read_frames(path)
    t1 = time.perf_counter()
    runs = build_runs(frames, codec, cfg)
    t2 = time.perf_counter()
    results = [analyze_run(r, cfg) for r in runs]
    t3 = time.perf_counter()
    total = t3 - t0
    doc = {
        "log": str(path), "frames": len(frames), "samples": sum(len(r) for r in runs),
        "read_s": t1 - t0, "rebuild_s": t2 - t1, "replay_and_fit_s": t3 - t2,
        "total_s": total, "frames_per_s": len(frames) / total,
        "online_reproduced": all(a.summary()["online"]["reproduced"] for a in results),
        "max_batch_error_rel": max(abs(p["batch_error_rel"]) for a in results
                                   for p in a.summary()["parameters"]
                                   if p.get("batch_error_rel") is not None
                                   and p["name"] in ("I", "f", "Bf", "inv_beta")),
    }
    print(f"{doc['frames']} frames, {doc['samples']} samples: read {doc['read_s']:.1f} s, "
          f"rebuild {doc['rebuild_s']:.1f} s, replay and fit {doc['replay_and_fit_s']:.1f} s; "
          f"total {total:.1f} s = {doc['frames_per_s']:.0f} frames/s; online estimates "
          f"{'reproduced' if doc['online_reproduced'] else 'NOT reproduced'}; largest batch "
          f"error of I, f, Bf, 1/beta {100 * doc['max_batch_error_rel']:.2f} %")
    if args.json:
        Path(args.json).write_text(json.dumps(doc, indent=2))


if __name__ == "__main__":
    main()
