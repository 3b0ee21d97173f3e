"""``gateway`` command line: ``simulate`` (no CAN), ``check`` (pre-flight check of a bus),
``run`` (on a CAN bus), ``stop`` (ask a running gateway to stop), ``setpoint``, ``demo``,
``analyze`` (offline estimation from CAN logs), ``sweep`` and ``monitor``.

This module only states what each command accepts; what a command does is in
:mod:`gateway.commands` (and :mod:`gateway.sweep`, :mod:`gateway.monitor`), imported once
the arguments are parsed: ``--help`` imports neither numba, scipy, matplotlib nor
python-can's log formats (only the command asked about is built, python-can's bus
arguments for the commands that open a bus).

Errors the user can fix print one line, ``error: ...``, and exit with code 2; ``--debug``
shows the traceback instead.
"""

from __future__ import annotations

import argparse
import importlib
import math
import os
import signal
import sys
import textwrap
import threading
import time
from pathlib import Path
from typing import Callable, Sequence

try:  # Ctrl-C while the interpreter starts is clean too
    from hydraulic_hil_dbc import binary_dbc_problem, one_line, realtime

    from . import __version__
    from .config import (CONTROLLERS, CYCLE_TOLERANCE, DEFAULT_PLANT, JITTER_LIMIT,
                         TIMEOUT_CYCLES, GatewayError)
except KeyboardInterrupt:
    sys.stderr.write("error: interrupted\n")
    raise SystemExit(130) from None

#: The longest a bus command may wait or run for (s): ``--give-up``, a plant emulator's
#: ``--duration``; beyond it a deadline no longer fits the machine's clock (11.6 days).
MAX_WAIT_S = 1e6
#: The longest ``gateway check`` (and ``run --preflight``) may listen (s): every frame
#: heard is kept in memory, some 3000 a second on the project's bus (an hour: 4 GB).
MAX_LISTEN_S = 3600.0
#: The width a command's description is wrapped to in its ``--help`` (its examples keep
#: their lines).
HELP_WIDTH = 88
#: ``gateway monitor``'s CPU priority below the loop's, when both share a machine.
MONITOR_NICE = 10
#: ``gateway monitor``'s fastest screen refresh (Hz): a terminal shows no more, and each
#: refresh costs CPU.
MAX_REFRESH_HZ = 60.0


def check_seconds(option: str, value: float | None, zero: bool = False,
                  most: float = MAX_WAIT_S) -> None:
    """A time option: finite, > 0 (``zero``: >= 0), at most ``most`` seconds."""
    if value is None:
        return
    if not (math.isfinite(value) and (value >= 0 if zero else value > 0)):
        raise GatewayError(f"{option} must be {'>= 0' if zero else 'a positive number of'} "
                           f"seconds, got {value}")
    if value > most:
        raise GatewayError(f"{option} must be at most {most:g} s, got {value:g}")


class Progress:
    """Long work's progress on stderr: a bar redrawn in place on a terminal, else (a
    log, a CI job, a pipe) from ``quiet_s`` seconds on a line at every tenth done and
    at least every ``every_s`` seconds, so that a job that runs for minutes says where
    it is, and a short one prints nothing. Call it with the fraction done (0..1);
    :meth:`done` ends it."""

    def __init__(self, label: str, quiet_s: float = 10.0, every_s: float = 30.0,
                 clock: Callable[[], float] = time.monotonic) -> None:
        self.label, self.quiet_s, self.every_s, self.clock = label, quiet_s, every_s, clock
        self.terminal = sys.stderr.isatty()
        self._start_s = clock()
        self._tenth, self._last_s, self._lines, self._ended = -1, -math.inf, 0, False

    def __call__(self, fraction: float) -> None:
        fraction = min(max(fraction, 0.0), 1.0)
        if self.terminal:
            n = int(30 * fraction)
            sys.stderr.write(f"\r{self.label} [{'#' * n}{'.' * (30 - n)}] "
                             f"{100 * fraction:3.0f}%")
            sys.stderr.flush()
            return
        tenth, now = int(10 * fraction), self.clock()
        if now - self._start_s < self.quiet_s and not (self._lines and fraction == 1.0):
            return
        if tenth > self._tenth or now - self._last_s >= self.every_s:
            self._tenth, self._last_s = max(tenth, self._tenth), now
            self._lines += 1
            sys.stderr.write(f"{self.label}: {100 * fraction:.0f} % "
                             f"({now - self._start_s:.0f} s)\n")
            sys.stderr.flush()

    def done(self) -> None:
        """The work is done: the bar at 100 % and its line ended (a line of lines only
        where some were written)."""
        if self._ended:
            return
        self._ended = True
        if self.terminal:
            self(1.0)
            sys.stderr.write("\n")
        elif self._lines and self._tenth < 10:
            self(1.0)


# -- what a command line names, checked before anything runs ----------------------
def check_plot_path(path: str | None) -> None:
    """A figure's file name must have a suffix matplotlib writes: checked before the run."""
    if path is None:
        return
    from matplotlib.figure import Figure

    formats = Figure().canvas.get_supported_filetypes()
    suffix = Path(path).suffix.lstrip(".").lower()
    if suffix not in formats:
        raise GatewayError(f"--plot {path}: unknown figure format {suffix!r} (use one of "
                           f"{', '.join(sorted(formats))})")


def log_format_problem(path: str) -> str | None:
    """Why python-can cannot write a log named ``path`` (its suffix), or None."""
    import can

    writers = {s.lower() for s in can.io.MESSAGE_WRITERS}
    suffixes = [s.lower() for s in Path(path).suffixes]
    suffix = suffixes[-1] if suffixes else ""
    if suffix == ".gz":  # a text format only (a binary one seeks back while it writes)
        real = suffixes[-2] if len(suffixes) > 1 else ""
        cls = can.io.MESSAGE_WRITERS.get(real)
        if cls is not None and issubclass(cls, can.io.generic.TextIOMessageWriter):
            return None
    elif suffix in writers:
        return None
    return (f"unknown log format {''.join(suffixes[-2:]) or '(no suffix)'!r} (python-can "
            f"writes {', '.join(sorted(writers))}, and the text ones .gz-compressed)")


#: Options that name a file a command writes, by attribute.
OUTPUT_OPTIONS = {"json": "--json", "plot": "--plot", "report": "--report", "log": "--log"}


def check_inputs(args: argparse.Namespace) -> None:
    """What the command line names, checked before anything runs (nothing is written on
    bad input): the outputs (:func:`check_outputs`) and the DBC file."""
    check_outputs(args)
    if hasattr(args, "dbc"):
        _check_dbc_file(args.dbc)


def check_outputs(args: argparse.Namespace) -> None:
    """Every output file's folder exists (nothing is created on the way: a typo in a
    path is refused before the run, not a folder tree), the figure and log formats are
    known."""
    for attr, option in OUTPUT_OPTIONS.items():
        path = getattr(args, attr, None)
        if not path or not isinstance(path, str):
            continue
        p = Path(path)
        if p.is_dir():
            raise GatewayError(f"{option} {path}: is a folder, not a file")
        if not p.parent.is_dir():
            raise GatewayError(f"{option} {path}: no folder {p.parent} (create it first)")
        if why := _unwritable(p):
            raise GatewayError(f"{option} {path}: cannot write it: {why}")
        if attr == "plot":
            check_plot_path(path)
        elif attr == "log" and (why := log_format_problem(path)):
            raise GatewayError(f"--log {path}: cannot log to it: {why}")


def _unwritable(path: Path) -> str | None:
    """Why a file cannot be written at ``path`` (its folder read-only, the file itself),
    or None: a temporary file made and removed in its folder (a permission check alone
    passes root on a read-only file system)."""
    import tempfile

    try:
        if path.exists() and not os.access(path, os.W_OK):
            return "the file is read-only"
        with tempfile.TemporaryFile(dir=path.parent):
            pass
    except OSError as exc:
        return f"{exc.strerror or exc} in {path.parent}"
    return None


def _check_dbc_file(path: str | None) -> None:
    """A binary file as the DBC is named as such (the parser would quote its bytes)."""
    path = path or os.environ.get("HIL_DBC")
    if path and (why := binary_dbc_problem(path)):
        raise GatewayError(why)


# -- what each command accepts ----------------------------------------------------------
def _bus_arguments(p: argparse.ArgumentParser) -> None:
    """python-can's own ``-i/-c/-b/--fd/--data-bitrate/--timing/--bus-kwargs`` (its
    ``can.cli``), with where an unset bus comes from."""
    import can.cli

    can.cli.add_bus_arguments(p)


def _profile_argument(p: argparse.ArgumentParser) -> None:
    p.add_argument("--profile", default=None, metavar="TOML",
                   help="device profile: which messages and signals of which DBC carry "
                        "the angle, pressures and valve command (default: the project's "
                        "emulator, dbc/hydraulic_hil.profile.toml)")


def _reference_argument(p: argparse.ArgumentParser) -> None:
    p.add_argument("--reference", default=None, metavar="REF",
                   help="the reference to follow: cycle (the config's [trajectory] "
                        "point-to-point cycle, the default), sine:CENTER_RAD,AMPLITUDE_RAD,"
                        "FREQUENCY_HZ, a CSV file of setpoints (rows t_s,angle_rad; "
                        "steps allowed: shaped to what the valve can drive), or bus (run, "
                        "demo: the profile's setpoint message, as gateway setpoint sends "
                        "it; a silent source holds); every reference starts where the "
                        "boom stands")


def _tolerance_arguments(p: argparse.ArgumentParser, timeout: bool = True) -> None:
    p.add_argument("--cycle-tolerance", type=float, default=CYCLE_TOLERANCE, metavar="F",
                   help="a needed message's mean cycle may be off the DBC's by this "
                        f"fraction (default {CYCLE_TOLERANCE:g})")
    p.add_argument("--jitter-limit", type=float, default=JITTER_LIMIT, metavar="F",
                   help="a needed message's p99 jitter may be at most this fraction of "
                        f"its cycle (default {JITTER_LIMIT:g})")
    if timeout:  # gateway run has its own --timeout-cycles, which the check then uses
        p.add_argument("--timeout-cycles", type=float, default=TIMEOUT_CYCLES, metavar="N",
                       help="a needed message's largest gap may be at most this many "
                            f"cycles (default {TIMEOUT_CYCLES:g}, the gateway's "
                            "staleness timeout)")


def _run_arguments(p: argparse.ArgumentParser) -> None:
    p.add_argument("--controller", default="diarc",
                   help=f"{', '.join(list(CONTROLLERS)[:-1])} or {list(CONTROLLERS)[-1]} "
                        "(default: diarc)")
    p.add_argument("--duration", type=float, default=20.0,
                   help="seconds of sample time to run (default 20)")
    p.add_argument("--config", default="default",
                   help="gateway TOML file or preset name (default: default)")
    p.add_argument("--timeout-cycles", type=float, default=TIMEOUT_CYCLES,
                   help="a sensor message is stale after this many DBC cycle times "
                        f"(default {TIMEOUT_CYCLES:g})")
    p.add_argument("--give-up", type=float, default=None, metavar="S",
                   help="stop with an error after S s without a sensor sample, also "
                        "when none came yet (default: the config's give_up_s, counted "
                        "from the last sample, the first one awaited for ever; 0: wait "
                        "for ever)")
    _reference_argument(p)
    realtime.add_arguments(p)


def _simulate(p: argparse.ArgumentParser) -> None:
    p.add_argument("--controller", default="diarc",
                   help=f"{', '.join(CONTROLLERS)}, or a comma-separated list "
                        "(default: diarc)")
    p.add_argument("--sensing", default="ideal",
                   help="the plant's sensors, as the plant factory names them; the project's: "
                        "ideal, realistic (20-bit encoder, no velocity, 10 kPa noise) or dbc "
                        "(quantised as the DBC does) (default: ideal)")
    p.add_argument("--duration", type=float, default=20.0, help="simulated seconds (default 20)")
    p.add_argument("--seed", type=int, default=0, help="sensor noise seed (default 0)")
    p.add_argument("--config", default=None,
                   help="gateway TOML file or preset name (default: the gateway preset named "
                        "as --plant-params if there is one, e.g. realistic, else default)")
    p.add_argument("--plant-params", default=None,
                   help="plant TOML file or preset name, passed to the plant factory")
    p.add_argument("--faults", "--scenario", dest="faults", default=None, metavar="FILE",
                   help="fault scenario TOML, the file plant-emulator run --faults takes, "
                        "passed to the plant factory; the project's plant applies at its "
                        "sample time the sensor faults (stuck, offset, drift, noise, "
                        "out_of_range), stuck_spool, ignore_commands, supply_drop and the "
                        "scheduled plant changes (payload, load_torque), and refuses the "
                        "faults about frames, which need a bus (--scenario: the same option)")
    _reference_argument(p)
    p.add_argument("--plant", default=DEFAULT_PLANT,
                   help=f"plant factory as module:callable (default: {DEFAULT_PLANT})")
    p.add_argument("--json", help="write the result as JSON to this file")
    p.add_argument("--plot", help="write a figure (PNG, SVG, PDF) to this file")


def _run(r: argparse.ArgumentParser) -> None:
    _bus_arguments(r)
    _run_arguments(r)
    r.add_argument("--dbc", default=None, help="DBC file (default: the project's)")
    _profile_argument(r)
    r.add_argument("--log", help="traffic log; format by suffix (.blf .asc .log .csv ...)")
    r.add_argument("--report", help="write the run report (JSON) to this file")
    r.add_argument("--plot", help="write a figure of tracking and estimates")
    r.add_argument("--arm", action="store_true",
                   help="send valve commands, after a passing pre-flight check (without "
                        "it the gateway runs dry: it computes and logs, and sends nothing)")
    r.add_argument("--dry-run", action="store_true",
                   help="compute, check and log the commands, send nothing (the default "
                        "until --arm)")
    r.add_argument("--preflight", dest="preflight_s", type=float, default=1.0, metavar="S",
                   help="seconds of pre-flight check before arming (default 1; 0 skips "
                        "it, for a lockstep emulator, which waits for the gateway)")
    _tolerance_arguments(r, timeout=False)
    r.add_argument("--busy-poll", action="store_true",
                   help="poll the bus instead of sleeping between frames: lowest latency "
                        "and fewest deadline misses, for one CPU core (a machine with a "
                        "core to spare; with chrt/taskset for a real-time setup)")
    r.add_argument("--no-kernel-filters", dest="kernel_filters", action="store_false",
                   help="on SocketCAN, read every frame on the bus (and log it) instead of "
                        "having the kernel keep the others off the loop's socket and "
                        "count them (the default)")
    r.add_argument("--python-cycle", dest="compiled_cycle", action="store_false",
                   help="run every sample through the Python control cycle, not the "
                        "compiled kernel that takes a steady loop's samples (the same "
                        "commands, byte for byte, in twice the time)")
    r.add_argument("--plant-lockstep", action="store_true",
                   help="the plant is an emulator in lockstep (plant-emulator run --mode "
                        "lockstep --profile ...) whose frames, a machine's, cannot say so: "
                        "judge the loop on the plant's clock, as with the project's frames")


def _check(c: argparse.ArgumentParser) -> None:
    _bus_arguments(c)
    c.add_argument("--dbc", default=None, help="DBC file (default: the project's)")
    _profile_argument(c)
    c.add_argument("--duration", type=float, default=2.0,
                   help="seconds to listen (default 2)")
    _tolerance_arguments(c)
    c.add_argument("--json", help="write the result as JSON to this file")


def _stop(st: argparse.ArgumentParser) -> None:
    _bus_arguments(st)
    st.add_argument("--dbc", default=None, help="DBC file (default: the project's)")
    st.add_argument("--reason", type=int, default=0,
                    help="0 operator (default), 1 emergency stop, 2 supervisor")


def _setpoint(sp: argparse.ArgumentParser) -> None:
    _bus_arguments(sp)
    _profile_argument(sp)
    sp.add_argument("--dbc", default=None, help="DBC file (default: the profile's, or the "
                                                "project's)")
    sp.add_argument("setpoint", metavar="SETPOINT",
                    help="a number (rad, or rad/s where the profile maps a velocity "
                         "demand), sine:CENTER,AMPLITUDE,FREQUENCY_HZ, or a CSV file of rows "
                         "t_s,value")
    sp.add_argument("--duration", type=float, default=None, metavar="S",
                    help="seconds to send (default: a file's length, else until Ctrl-C)")


def _demo(d: argparse.ArgumentParser) -> None:
    _run_arguments(d)
    _profile_argument(d)
    d.add_argument("--mode", choices=("auto", "realtime", "lockstep"), default="auto",
                   help="the plant emulator's clock: realtime, lockstep (it waits for each "
                        "command: no deadline to miss), or auto (the default): realtime "
                        "where a probe of this machine finds it holds the loop's period, "
                        "else lockstep, with a line that says why")
    d.add_argument("--sensing", default="dbc", choices=("ideal", "realistic", "dbc"),
                   help="the emulator's sensors (default: dbc)")
    d.add_argument("--channel", default="vcan0",
                   help="SocketCAN channel to use if up (default: vcan0)")
    d.add_argument("--wire-bitrate", dest="bitrate", type=int, default=None, metavar="BPS",
                   help="give every frame its time on the wire at this bitrate (bit/s: "
                        "stuff bits, arbitration by ID, a queue past 100 %% load; the "
                        "emulator models the bus); report.json's bus shows the load "
                        "(default: instant frames)")
    d.add_argument("--out", default="out/demo", help="output folder (default: out/demo)")
    d.add_argument("--log-format", default=".blf", help="traffic log suffix (default .blf)")


def _analyze(a: argparse.ArgumentParser) -> None:
    a.add_argument("logs", nargs="+", metavar="LOG", help="log files")
    a.add_argument("--dbc", default=None, help="DBC file (default: the project's)")
    _profile_argument(a)
    a.add_argument("--config", default="default",
                   help="gateway TOML file or preset name the run used (default: default)")
    a.add_argument("--json", help="write the results as JSON to this file")
    a.add_argument("--plot", help="write a figure per run (PNG, SVG, PDF); with several "
                                  "runs, _<run> is added to the name")
    a.add_argument("--report", help="write a Markdown report (embedding the plots)")
    a.add_argument("--jobs", type=int, default=1, help="logs analysed in parallel (default 1)")
    a.add_argument("--scheduler", default=None, metavar="ADDRESS",
                   help="run on this Dask cluster (e.g. tcp://host:8786); the workers must "
                        "be able to read the log paths")


def _sweep(p: argparse.ArgumentParser) -> None:
    p.add_argument("spec", metavar="SPEC", help="sweep spec (TOML)")
    p.add_argument("--jobs", type=int, default=1, metavar="N",
                   help="points run in parallel in N processes (default 1)")
    p.add_argument("--scheduler", default=None, metavar="ADDRESS",
                   help="run on this Dask cluster (e.g. tcp://host:8786); the workers must "
                        "have this package and see the spec's plant and scenario files")
    p.add_argument("--json", metavar="FILE", help="write every row and the aggregate as JSON")
    p.add_argument("--plot", metavar="FILE",
                   help="write a figure (PNG, SVG, PDF): the error against each swept value")
    p.add_argument("--duration", type=float, default=None, metavar="S",
                   help="simulated seconds per point (default: the spec's duration_s)")
    p.add_argument("--quiet", action="store_true", help="no progress and no table")


def _monitor(p: argparse.ArgumentParser) -> None:
    _bus_arguments(p)
    p.add_argument("--dbc", default=None, help="DBC file (default: the project's)")
    _profile_argument(p)
    p.add_argument("--replay", metavar="LOG", default=None,
                   help="drive the view from a python-can log (.blf .asc .log .csv ...) at "
                        "its recorded pace instead of a bus")
    p.add_argument("--speed", type=float, default=1.0,
                   help="replay at this many times the recorded pace (default 1)")
    p.add_argument("--once", action="store_true",
                   help="no live view: print one plain-text snapshot after --duration "
                        "seconds (or at the end of a replay) and exit")
    p.add_argument("--duration", type=float, default=None, metavar="S",
                   help="with --once, seconds before the snapshot (default: 2 on a bus, "
                        "the whole log on a replay); without, the live view ends after S "
                        "seconds")
    p.add_argument("--json", metavar="FILE", help="with --once, also write the snapshot as JSON")
    p.add_argument("--refresh", type=float, default=12.5, metavar="HZ",
                   help=f"screen refreshes per second (default 12.5, at most "
                        f"{MAX_REFRESH_HZ:g})")
    p.add_argument("--stale-cycles", type=float, default=TIMEOUT_CYCLES, metavar="N",
                   help="a message is stale after N of its cycle times without a frame "
                        f"(default {TIMEOUT_CYCLES:g})")
    p.add_argument("--nice", type=int, default=MONITOR_NICE, metavar="N",
                   help="lower the monitor's CPU priority by N, 0..19 (default "
                        "%(default)s; 0 keeps it): on the loop's machine the loop goes first")


_BUS = ("where no -i/-c is given, python-can takes the bus from CAN_INTERFACE and "
        "CAN_CHANNEL or ~/.canrc")


class Command:
    """One subcommand: its help line, description, examples, the function that adds
    its arguments and the one that runs it (``module:function``, imported when run)."""

    def __init__(self, summary: str, description: str, examples: Sequence[str],
                 arguments: Callable[[argparse.ArgumentParser], None], handler: str) -> None:
        self.summary, self.description, self.examples = summary, description, examples
        self.arguments, self.handler = arguments, handler

    def epilog(self) -> str:
        return "examples:\n" + "\n".join(f"  {e}" for e in self.examples)


COMMANDS: dict[str, Command] = {
    "simulate": Command(
        "closed loop without CAN, in simulated time",
        "Run DIARC and/or DARC against the simulated plant at the loop rate, and report "
        "tracking and estimation.",
        ["gateway simulate --controller diarc,darc",
         "gateway simulate --plant-params realistic --sensing realistic --plot run.png",
         "gateway simulate --reference sine:0.6,0.2,0.5 --json run.json"],
        _simulate, "commands:cmd_simulate"),
    "run": Command(
        "run the controller on a CAN bus",
        "Event-driven DIARC/DARC on a CAN bus: decode the sensor frames, check them, "
        f"compute, encode and send the valve command; log traffic and report loop timing; "
        f"{_BUS}.",
        ["gateway run -i socketcan -c vcan0 --duration 10 --log run.blf --report run.json",
         "gateway run -i socketcan -c can0 --profile machine.profile.toml --arm",
         "gateway run -i socketcan -c can0 --config realistic --realtime --cpu 1 --arm"],
        _run, "commands:cmd_run"),
    "check": Command(
        "pre-flight check of a bus before arming",
        "Listen to the bus (sending nothing) and judge it against the DBC: the interface's "
        "state and bitrate (SocketCAN), bus load, each message's cycle time and jitter, "
        "length, counter and CRC, unknown frames; on a J1939 DBC frames matched by PGN and "
        "source address, the address claims heard, unknown PGNs. Exit 0 when all the "
        "gateway needs is there and healthy, 1 when not, 2 on a usage or bus error; "
        f"{_BUS}.",
        ["gateway check -i socketcan -c vcan0",
         "gateway check -i socketcan -c can0 --profile machine.profile.toml --json check.json"],
        _check, "commands:cmd_check"),
    "stop": Command(
        "ask a running gateway to stop (a StopRequest frame)",
        "Send the DBC's StopRequest once: a gateway on the bus sends the stop command "
        f"(valve to null) and ends; {_BUS}.",
        ["gateway stop -i socketcan -c vcan0", "gateway stop -i socketcan -c can0 --reason 1"],
        _stop, "commands:cmd_stop"),
    "setpoint": Command(
        "send setpoints for a gateway run --reference bus",
        "Send the profile's setpoint message (the project's: Setpoint.SetpointAngle) "
        "every cycle of it, as an operator's panel or a planner would: a gateway run with "
        "--reference bus follows it, shaped to what the valve can drive, and holds where "
        f"this stops; {_BUS}.",
        ["gateway setpoint -i socketcan -c vcan0 0.9",
         "gateway setpoint -i socketcan -c vcan0 sine:0.6,0.2,0.25 --duration 20"],
        _setpoint, "commands:cmd_setpoint"),
    "demo": Command(
        "gateway and plant emulator together, in one command",
        "Start the plant emulator on vcan0 as a separate process if vcan0 is up, else "
        "both on python-can's in-process virtual bus; run the gateway; print a summary "
        "and write the traffic log, report and plot.",
        ["gateway demo", "gateway demo --duration 5 --mode lockstep",
         "gateway demo --profile dbc/example_machine.profile.toml --out out/machine"],
        _demo, "commands:cmd_demo"),
    "analyze": Command(
        "estimate the plant's parameters from CAN logs",
        "Read CAN logs (any format python-can reads, by suffix: .blf .asc .log .csv .trc "
        ".mf4, and .gz of the text ones), rebuild the loop's samples with the DBC, replay "
        "the online estimator and fit the parameters by bounded batch least squares, with "
        "uncertainties.",
        ["gateway analyze out/demo/traffic.blf",
         "gateway analyze run1.blf run2.asc --jobs 2 --json fit.json --plot fit.png "
         "--report fit.md"],
        _analyze, "commands:cmd_analyze"),
    "sweep": Command(
        "robustness study: many closed-loop simulations from a spec",
        "Run the closed loop (as `gateway simulate`) on every point of a sweep spec (TOML: "
        "a grid and/or random draws over plant and gateway configuration keys, seeds, "
        "sensing and controllers; see gateway/sweeps/), and print the median and worst "
        "per controller and case. Exit 0 when every point ran, 1 when some failed (rows "
        "with their error), 2 on a bad spec.",
        ["gateway sweep gateway/sweeps/real_machine.toml --jobs 2 --json sweep.json",
         "gateway sweep my_spec.toml --duration 5 --plot sweep.png"],
        _sweep, "commands:cmd_sweep"),
    "monitor": Command(
        "live terminal view of a running loop (listens only)",
        "Listen to the bus (sending nothing) and show the running loop: the gateway's mode "
        "and fault flags, its estimates against the plant's truth, its counters and "
        "sample-to-command latency, each message's rate and age, and plots of the angle "
        "and the valve's following error. q or Ctrl-C quits. Exit 0; 1 with --once when "
        f"no frame was heard; 2 on a usage or bus error; {_BUS}.",
        ["gateway monitor -i socketcan -c vcan0",
         "gateway monitor --replay out/demo/traffic.blf --once --json snapshot.json"],
        _monitor, "commands:cmd_monitor"),
}


def build_parser(only: str | None = None) -> argparse.ArgumentParser:
    """The ``gateway`` parser: every subcommand with its arguments, or (``only``, the
    command a command line names, ``""`` for none) its arguments only, so that parsing
    imports what that command's options need and no more."""
    parser = argparse.ArgumentParser(
        prog="gateway", description="DIARC/DARC gateway for a valve-controlled hydraulic "
                                    "joint.",
        epilog="start with: gateway demo (the gateway against the plant emulator, one "
               "minute); gateway COMMAND --help for each command's options and examples",
        formatter_class=argparse.RawDescriptionHelpFormatter)
    parser.add_argument("--version", action="version", version=f"%(prog)s {__version__}")
    parser.add_argument("--debug", action="store_true", help="show tracebacks on errors")
    sub = parser.add_subparsers(dest="command", required=True, metavar="COMMAND")
    for name, command in COMMANDS.items():
        p = sub.add_parser(name, help=command.summary,
                           description=textwrap.fill(command.description, HELP_WIDTH),
                           epilog=command.epilog(),
                           formatter_class=argparse.RawDescriptionHelpFormatter)
        if only is None or only == name:
            command.arguments(p)
        p.set_defaults(handler=command.handler)
    return parser


def _command_in(argv: Sequence[str]) -> str:
    """The subcommand a command line names (its first word that is no option: the
    top-level options take no value), or ``""``."""
    return next((a for a in argv if not a.startswith("-")), "")


def main(argv: Sequence[str] | None = None) -> int:
    """The command line: exit 0 (1: a command's verdict), 2 with one ``error: ...`` line
    for an input the user can fix, 130 with ``error: interrupted`` for Ctrl-C at any
    moment (while the parser is built, the run, the output written)."""
    try:
        return _main(sys.argv[1:] if argv is None else list(argv))
    except KeyboardInterrupt:
        print("error: interrupted", file=sys.stderr)
        return 130


def _main(argv: list[str]) -> int:
    handlers = {sig: signal.getsignal(sig) for sig in (signal.SIGINT, signal.SIGTERM)}
    args = None
    try:
        args = build_parser(_command_in(argv)).parse_args(argv)
        module, name = args.handler.split(":")
        run = getattr(importlib.import_module(f".{module}", __package__), name)
        from hydraulic_hil_dbc import announce_compiles

        announce_compiles(lambda line: print(line, file=sys.stderr, flush=True))
        check_inputs(args)  # before anything runs: nothing is written on bad input
        return run(args)
    except (GatewayError, ValueError, OSError) as exc:
        if args is None or args.debug:
            raise
        print(f"error: {one_line(str(exc))}", file=sys.stderr)
        return 2
    except KeyboardInterrupt:
        print("error: interrupted", file=sys.stderr)
        return 130
    finally:  # a run's SIGINT and SIGTERM handlers (called in-process, as by a test)
        for sig, handler in handlers.items():
            if handler is not None and threading.current_thread() is threading.main_thread():
                signal.signal(sig, handler)


if __name__ == "__main__":
    sys.exit(main())
