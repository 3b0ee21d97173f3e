"""``gateway`` command line: ``gateway simulate ...`` (more subcommands follow the CAN loop).

Errors the user can fix print one line, ``error: ...``, and exit with code 2; ``--debug``
shows the traceback instead.
"""

from __future__ import annotations

import argparse
import json
import sys
from pathlib import Path
from typing import Callable, Sequence

from .config import GatewayError, load_config
from .simulate import DEFAULT_PLANT, load_plant_factory, make_plant, simulate


def _progress(label: str) -> Callable[[float], None] | None:
    """A one-line progress bar on a terminal; nothing when stderr is not a terminal."""
    if not sys.stderr.isatty():
        return None

    def show(fraction: float) -> None:
        n = int(30 * fraction)
        sys.stderr.write(f"\r{label} [{'#' * n}{'.' * (30 - n)}] {100 * fraction:3.0f}%")
        sys.stderr.flush()

    return show


def _cmd_simulate(args: argparse.Namespace) -> int:
    cfg = load_config(args.config)
    factory = load_plant_factory(args.plant)
    controllers = [c.strip() for c in args.controller.split(",") if c.strip()]
    if not controllers:
        raise GatewayError("--controller names no controller")
    runs = []
    for name in controllers:
        plant = make_plant(factory, args.sensing, args.seed, args.plant_params)
        bar = _progress(f"{name:6s}")
        run = simulate(cfg, name, plant, args.duration, args.sensing, bar)
        if bar is not None:
            bar(1.0)
            sys.stderr.write("\n")
        runs.append(run)
    summaries = [r.summary() for r in runs]
    for s in summaries:
        tr, par = s["tracking"], s["parameters"]
        print(f"{s['controller']:6s} {s['sensing']:9s} max |e| = {tr['max_abs_error_rad']:.3e} rad"
              f"  rms = {tr['rms_error_rad']:.3e} rad  wall = {s['wall_time_s']:.2f} s")
        if par["true"] is not None:
            cells = []
            for n, t, e in zip(par["names"], par["true"], par["estimate_final"]):
                if t:
                    cells.append(f"{n} {100 * (e - t) / t:+.2f}%")
            print("       final estimate error: " + ", ".join(cells))
    if args.json:
        doc = summaries[0] if len(summaries) == 1 else summaries
        Path(args.json).parent.mkdir(parents=True, exist_ok=True)
        Path(args.json).write_text(json.dumps(doc, indent=2) + "\n")
    if args.plot:
        from .plots import plot_runs

        Path(args.plot).parent.mkdir(parents=True, exist_ok=True)
        plot_runs(runs, args.plot)
    return 0


def build_parser() -> argparse.ArgumentParser:
    parser = argparse.ArgumentParser(
        prog="gateway", description="DIARC/DARC gateway for a valve-controlled hydraulic joint.")
    parser.add_argument("--debug", action="store_true", help="show tracebacks on errors")
    sub = parser.add_subparsers(dest="command", required=True)

    p = sub.add_parser("simulate", help="closed loop without CAN, in simulated time",
                       description="Run DIARC and/or DARC against the simulated plant at the "
                                   "loop rate, and report tracking and estimation.")
    p.add_argument("--controller", default="diarc",
                   help="diarc, darc, or a comma-separated list (default: diarc)")
    p.add_argument("--sensing", default="ideal", help="ideal or realistic (default: ideal)")
    p.add_argument("--duration", type=float, default=20.0, help="simulated seconds (default 20)")
    p.add_argument("--seed", type=int, default=0, help="sensor noise seed (default 0)")
    p.add_argument("--config", default="default",
                   help="gateway TOML file or preset name (default: default)")
    p.add_argument("--plant-params", default=None,
                   help="plant TOML file or preset name, passed to the plant factory")
    p.add_argument("--plant", default=DEFAULT_PLANT,
                   help=f"plant factory as module:callable (default: {DEFAULT_PLANT})")
    p.add_argument("--json", help="write the result as JSON to this file")
    p.add_argument("--plot", help="write a figure (PNG, SVG, PDF) to this file")
    p.set_defaults(func=_cmd_simulate)
    return parser


def main(argv: Sequence[str] | None = None) -> int:
    parser = build_parser()
    args = parser.parse_args(argv)
    try:
        return args.func(args)
    except (GatewayError, ValueError, OSError) as exc:
        if args.debug:
            raise
        print(f"error: {exc}", file=sys.stderr)
        return 2
    except KeyboardInterrupt:
        print("error: interrupted", file=sys.stderr)
        return 130


if __name__ == "__main__":
    sys.exit(main())
