"""``gateway`` command line: ``simulate`` (no CAN), ``check`` (pre-flight check of a bus),
``run`` (on a CAN bus), ``stop`` (ask a running gateway to stop), ``demo``, ``analyze``
(offline estimation from CAN logs).

Errors the user can fix print one line, ``error: ...``, and exit with code 2; ``--debug``
shows the traceback instead.
"""

from __future__ import annotations

import argparse
import json
import math
import os
import signal
import logging
import sys
import threading
import time
from pathlib import Path
from typing import TYPE_CHECKING, Callable, Sequence

try:  # seconds on a slow machine (python-can, numpy, numba): Ctrl-C meanwhile is clean
    import can
    import can.cli
    from hydraulic_hil_dbc import realtime
    from hydraulic_hil_dbc.wire import bitrate_problem

    from . import monitor, sweep
    from .config import GatewayError, config_for_machine, load_config
    from .controller import CONTROLLERS
    from .node import GatewayOptions
    from .session import (BusError, RunSettings, cycles_ms as session_cycles_ms, open_bus,
                          run_demo, run_gateway)
    from .simulate import DEFAULT_PLANT, load_plant_factory, make_plant, simulate
    from .timing import TIMEOUT_CYCLES
    from .trajectory import StreamSpec, parse_reference
except KeyboardInterrupt:
    sys.stderr.write("error: interrupted\n")
    raise SystemExit(130) from None

log = logging.getLogger(__name__)

if TYPE_CHECKING:
    from .check import CheckResult, LinkInfo
    from .codec import GatewayCodec
    from .node import GatewayNode


def _progress(label: str) -> Callable[[float], None] | None:
    """A one-line progress bar on a terminal; nothing when stderr is not a terminal."""
    if not sys.stderr.isatty():
        return None

    def show(fraction: float) -> None:
        n = int(30 * fraction)
        sys.stderr.write(f"\r{label} [{'#' * n}{'.' * (30 - n)}] {100 * fraction:3.0f}%")
        sys.stderr.flush()

    return show


def _check_plot_path(path: str | None) -> None:
    """A figure's file name must have a suffix matplotlib writes: checked before the run."""
    if path is None:
        return
    from matplotlib.figure import Figure

    formats = Figure().canvas.get_supported_filetypes()
    suffix = Path(path).suffix.lstrip(".").lower()
    if suffix not in formats:
        raise GatewayError(f"--plot {path}: unknown figure format {suffix!r} (use one of "
                           f"{', '.join(sorted(formats))})")


#: The longest a bus command may wait or run for (s): ``--give-up``, a plant emulator's
#: ``--duration``; beyond it a deadline no longer fits the machine's clock (11.6 days).
MAX_WAIT_S = 1e6
#: The longest ``gateway check`` (and ``run --preflight``) may listen (s): every frame
#: heard is kept in memory, some 3000 a second on the project's bus (an hour: 4 GB).
MAX_LISTEN_S = 3600.0


def _check_seconds(option: str, value: float | None, zero: bool = False,
                   most: float = MAX_WAIT_S) -> None:
    """A time option: finite, > 0 (``zero``: >= 0), at most ``most`` seconds."""
    if value is None:
        return
    if not (math.isfinite(value) and (value >= 0 if zero else value > 0)):
        raise GatewayError(f"{option} must be {'>= 0' if zero else 'a positive number of'} "
                           f"seconds, got {value}")
    if value > most:
        raise GatewayError(f"{option} must be at most {most:g} s, got {value:g}")


def _check_run_duration(args: argparse.Namespace, codec: "GatewayCodec") -> None:
    """A bus run's ``--duration``: at least one sample period of the DBC's, at most what
    the run's trace (kept in memory, as ``simulate``'s) holds."""
    from .simulate import MAX_SAMPLES

    period = codec.cycle_s(codec.encoder.frame_id)
    if args.duration < period * (1 - 1e-9):
        raise GatewayError(f"--duration must be at least one sample period ({period:g} s), "
                           f"got {args.duration:g}")
    if args.duration / period > MAX_SAMPLES:
        raise GatewayError(f"--duration must be at most {MAX_SAMPLES * period:g} s at a "
                           f"{period * 1e3:g} ms period (the run's trace is kept in memory: "
                           f"{MAX_SAMPLES:.0e} samples), got {args.duration:g}")


def _log_format_problem(path: str) -> str | None:
    """Why python-can cannot write a log named ``path`` (its suffix), or None."""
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


def _check_outputs(args: argparse.Namespace) -> None:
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
            _check_plot_path(path)
        elif attr == "log" and (why := _log_format_problem(path)):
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
    if not path:
        return
    from hydraulic_hil_dbc import MAX_DBC_BYTES

    try:
        if Path(path).stat().st_size > MAX_DBC_BYTES:
            return  # the DBC loader refuses it by its size, unread
        data = Path(path).read_bytes()
    except OSError:
        return  # the DBC loader names the file and the reason
    import re

    # Control codes, not text: cantools reads any byte (cp1252, undecodable ones replaced).
    bad = re.search(rb"[\x00-\x08\x0e-\x1f\x7f]", data)
    if bad is not None:
        raise GatewayError(f"{path}: not a DBC file (binary data at byte {bad.start()})")


def _one_line(text: str) -> str:
    """An error message as one line of printable text: whatever a parser quoted from a
    bad file cannot spread over lines or reach the terminal as control codes."""
    text = " ".join(part.strip() for part in text.splitlines() if part.strip())
    return "".join(c if c.isprintable() else f"\\x{ord(c):02x}" if ord(c) < 256
                   else f"\\u{ord(c):04x}" for c in text)


def _cmd_simulate(args: argparse.Namespace) -> int:
    _check_plot_path(args.plot)
    if args.seed < 0:
        raise GatewayError(f"--seed must be >= 0, got {args.seed}")
    config = config_for_machine(args.config, args.plant_params)
    cfg = load_config(config)
    factory = load_plant_factory(args.plant)
    reference = parse_reference(args.reference)
    if isinstance(reference, StreamSpec):
        raise GatewayError("--reference bus needs a bus: simulate follows cycle, sine:... or "
                           "a setpoint file (run and demo follow the bus)")
    controllers = [c.strip() for c in args.controller.split(",") if c.strip()]
    if not controllers:
        raise GatewayError("--controller names no controller")
    runs, injected = [], []
    for name in controllers:
        plant = make_plant(factory, args.sensing, args.seed, args.plant_params, args.faults)
        bar = _progress(f"{name:6s}")
        run = simulate(cfg, name, plant, args.duration, args.sensing, bar, reference)
        if bar is not None:
            bar(1.0)
            sys.stderr.write("\n")
        runs.append(run)
        # What the plant says it injected (samples in force per fault), if it says.
        counts = getattr(plant, "faults_injected", None) if args.faults else None
        injected.append({"faults_injected": dict(counts)} if isinstance(counts, dict) else {})
    summaries = [{**r.summary(), "config": config, **faults}
                 for r, faults in zip(runs, injected)]
    print(f"config {config}, plant {args.plant_params or 'default'}")
    for s in summaries:
        tr, par = s["tracking"], s["parameters"]
        late = tr["max_abs_error_after_startup_rad"]
        print(f"{s['controller']:6s} {s['sensing']:9s} max |e| = {tr['max_abs_error_rad']:.3e} rad"
              f" at {tr['time_of_max_error_s']:.2f} s"
              + ("" if late is None else f", after start-up {late:.3e} rad")
              + f"  rms = {tr['rms_error_rad']:.3e} rad  wall = {s['wall_time_s']:.2f} s")
        print(f"       command at its limit {100 * tr['command_at_limit_share']:.2f} % of samples"
              + ("" if late is None else
                 f" ({100 * tr['command_at_limit_share_after_startup']:.2f} % after start-up)")
              + (f", chatter (std of du) {tr['command_step_std_v']:.3g} V"
                 if tr["command_step_std_v"] is not None else ""))
        if par["true"] is not None:
            cells = []
            for n, t, e in zip(par["names"], par["true"], par["estimate_final"]):
                if t:
                    cells.append(f"{n} {100 * (e - t) / t:+.2f}%")
            print("       final estimate error: " + ", ".join(cells))
        if par.get("changes_detected"):
            at = ", ".join(f"{t:.2f}" for t in par.get("changes_at_s") or ())
            print(f"       parameter changes (a payload, a load) seen by the estimator: "
                  f"{par['changes_detected']}" + (f", at {at} s" if at else ""))
        ref = s.get("reference") or {}
        if ref.get("slowed"):
            print(f"       {ref['slowed']}")
        if any((s.get("sensor_steps") or {}).values()):
            print("       pressure readings stepping (offsets taken out, learning held): "
                  + ", ".join(f"{k} {n}" for k, n in s["sensor_steps"].items() if n)
                  + f", first at {s['first_sensor_step_s']:.3f} s")
        if any((s.get("sensor_drifts") or {}).values()):
            print("       pressure readings drifting (taken out as they drift, learning "
                  "held): " + ", ".join(f"{k} {n}" for k, n in s["sensor_drifts"].items() if n)
                  + f", first at {s['first_sensor_drift_s']:.3f} s")
        if "faults_injected" in s:
            print("       faults injected (samples in force): " + (", ".join(
                f"{label} {n}" for label, n in s["faults_injected"].items()) or "none"))
    if args.json:
        doc = summaries[0] if len(summaries) == 1 else summaries
        Path(args.json).parent.mkdir(parents=True, exist_ok=True)
        Path(args.json).write_text(json.dumps(doc, indent=2) + "\n")
    if args.plot:
        from .plots import plot_runs

        Path(args.plot).parent.mkdir(parents=True, exist_ok=True)
        plot_runs(runs, args.plot)
    return 0


def _summary_table(report: dict) -> str:
    tr, par, loop = report["tracking"], report["parameters"], report["loop"]
    lines = [f"controller {report['controller']}, plant clock {report['plant_clock']}, "
             f"{loop['cycles']} cycles in {report['wall_time_s']:.1f} s wall"]
    if tr["max_abs_error_rad"] is not None:
        lines.append(f"tracking   max |e| {tr['max_abs_error_rad']:.3e} rad, "
                     f"rms {tr['rms_error_rad']:.3e} rad")
    ref = report.get("reference") or {}
    if ref.get("slowed"):
        lines.append(f"reference  {ref['slowed']}")
    if ref.get("kind") == "bus":
        losses = ref["losses"]
        lines.append(f"reference  {ref['setpoints']} setpoints from {ref['source']}"
                     + (f", {ref['clipped']} clipped to the soft limits" if ref["clipped"] else "")
                     + (f", lost {len(losses)} times (first at {losses[0]['lost_at_s']:.2f} s: "
                        f"held)" if losses else ", never lost"))
    lines.append(f"{'parameter':10s} {'estimate':>12s} {'true':>12s} {'error':>8s}")
    true = par["true"] or [None] * len(par["names"])
    for n, e, t in zip(par["names"], par["estimate_final"], true):
        err = f"{100 * (e - t) / t:+7.2f}%" if t else "       -"
        ts = f"{t:12.4g}" if t is not None else f"{'?':>12s}"
        lines.append(f"{n:10s} {e:12.4g} {ts} {err}")
    lines.append(f"{'timing us':10s} {'p50':>9s} {'p99':>9s} {'max':>9s}")
    for key in ("period_us", "latency_us", "compute_us"):
        v = loop[key]
        if v["p50"] is not None:
            lines.append(f"{key[:-3]:10s} {v['p50']:9.1f} {v['p99']:9.1f} {v['max']:9.1f}")
    lines.append("events     " + ", ".join(
        f"{k} {loop[k]}" for k in ("deadline_misses", "stale_events", "crc_errors",
                                   "counter_jumps", "safe_state_entries", "unknown_frames")))
    bus = report.get("bus") or {}
    plan, wire = bus.get("planned_load"), bus.get("wire")
    if plan is not None:
        heard = "" if wire is None or wire["load_percent"] is None else \
            f", carried {wire['load_percent']:.0f} % (queue delay p99 " \
            f"{wire['queue_delay_us']['p99']:.0f} us, " \
            f"{wire['queue_full'] + wire['queue_full_other']} refused)"
        lines.append(f"bus        {plan['bitrate_bps'] / 1e3:g} kbit/s: the DBC's messages "
                     f"need {plan['load_percent']:.0f} % (worst case){heard}")
    return "\n".join(lines)


def _settings(args: argparse.Namespace) -> RunSettings:
    """``gateway run``'s (or ``demo``'s) options as the run's settings."""
    options = GatewayOptions(controller=args.controller, duration_s=args.duration,
                             timeout_cycles=args.timeout_cycles,
                             busy_poll=getattr(args, "busy_poll", False),
                             wake_early_s=getattr(args, "wake_early_us", 0.0) * 1e-6,
                             dry_run=not getattr(args, "arm", True),
                             first_sample_s=args.give_up or 0.0,
                             reference=parse_reference(args.reference),
                             kernel_filters=getattr(args, "kernel_filters", True),
                             compiled_cycle=getattr(args, "compiled_cycle", True),
                             plant_lockstep=getattr(args, "plant_lockstep", False))
    # An explicit --give-up also holds before the first sample; without it (the
    # config's give_up_s) the gateway waits for a plant that starts after it.
    return RunSettings(options, args.config, args.give_up, args.log, args.report, args.plot,
                       realtime.request_from(args), getattr(args, "interface", None),
                       getattr(args, "channel", None), _bitrate(args))


def _print_result(report: dict) -> None:
    print(_summary_table(report))
    if report["error"]:
        print(f"error: {report['error']}", file=sys.stderr)
    print(f"verdict: {report['verdict']['line']}")
    if report["verdict"]["hint"]:
        print(f"hint: {report['verdict']['hint']}")


def _show_progress(node: "GatewayNode") -> Callable[[], None] | None:
    """On a terminal, the run's progress line (:meth:`GatewayNode.progress`) on stderr
    every second while the loop runs; returns the call that ends it. Nothing when
    stderr is not a terminal."""
    if not sys.stderr.isatty():
        return None
    done = threading.Event()

    def show() -> None:
        while not done.wait(1.0):
            sys.stderr.write(f"\r{node.progress()}")
            sys.stderr.flush()

    thread = threading.Thread(target=show, name="progress", daemon=True)
    thread.start()

    def end() -> None:
        done.set()
        thread.join()
        sys.stderr.write("\n")

    return end


def _check_run_args(args: argparse.Namespace) -> None:
    if args.controller not in CONTROLLERS:
        raise GatewayError(f"unknown controller {args.controller!r} (choose from "
                           f"{', '.join(CONTROLLERS)})")
    _check_seconds("--duration", args.duration, most=math.inf)  # bounds: _check_run_duration
    if not (math.isfinite(args.timeout_cycles) and args.timeout_cycles >= 1):
        raise GatewayError(f"--timeout-cycles must be >= 1, got {args.timeout_cycles}")
    _check_seconds("--give-up", args.give_up, zero=True)
    realtime.check(realtime.request_from(args))


def _stop_on_signals() -> threading.Event:
    stop = threading.Event()
    for sig in (signal.SIGINT, signal.SIGTERM):
        signal.signal(sig, lambda *_: stop.set())
    return stop


def _codec(args: argparse.Namespace) -> "GatewayCodec":
    """The codec of ``--profile`` (its DBC, or ``--dbc``), else the project's profile
    on ``--dbc``."""
    from .codec import open_codec

    return open_codec(getattr(args, "profile", None), args.dbc)


def _check_bus(args: argparse.Namespace, duration_s: float,
               bus: can.BusABC | None = None) -> CheckResult:
    """``gateway check``'s verdict on ``duration_s`` s of the bus (opened here unless
    ``bus`` is given); prints its table. A SocketCAN interface that is down is judged
    without listening; one that does not exist is a :class:`BusError`. A J1939 DBC
    without ``--profile`` needs :func:`~gateway.check.j1939_inputs`, its cycle times
    and counters the DBC's."""
    from .check import check_frames, is_j1939, j1939_inputs, link_info, listen, table
    from .codec import load_dbc

    integrity: dict[str, tuple[str, str | None]] | None = None
    cycles_ms: dict[str, float] | None = None
    if not getattr(args, "profile", None) and is_j1939(
            db := load_dbc(args.dbc, device_messages=False)):
        needed = j1939_inputs(db)
    else:
        codec = _codec(args)
        db = codec.db
        # A CANopen valve sends its TPDO only once the gateway has started it.
        valve = None if codec.profile.canopen else codec.valve_status
        needed = {m.name for m in (codec.encoder, codec.pressures, valve) if m}
        integrity = codec.integrity()
        cycles_ms = session_cycles_ms(codec)
    link = None
    if getattr(args, "interface", None) == "socketcan" and getattr(args, "channel", None):
        link = link_info(args.channel)
        if link is None:
            raise BusError(f"cannot open CAN bus: no such CAN interface {args.channel!r}")
    bitrate = _bitrate(args, link)
    frames: list[can.Message] = []
    if bus is not None:
        frames = listen(bus, duration_s)
    elif link is None or link.up:
        bus = open_bus(args)
        try:
            frames = listen(bus, duration_s)
        finally:
            bus.shutdown()
    result = check_frames(frames, db, needed, duration_s, link, args.cycle_tolerance,
                          integrity=integrity, cycles_ms=cycles_ms,
                          jitter_limit=args.jitter_limit, timeout_cycles=args.timeout_cycles,
                          bitrate_bps=bitrate)
    print(table(result))
    return result


def _bitrate(args: argparse.Namespace, link: "LinkInfo | None" = None) -> int | None:
    """The bus's bitrate (bit/s): the SocketCAN interface's (``link``), else python-can's
    ``-b/--bitrate``, else None (a virtual bus has none)."""
    if link is not None and link.bitrate_bps:
        return int(link.bitrate_bps)
    bitrate = getattr(args, "bitrate", None)
    if bitrate is None:
        return None
    why = bitrate_problem(bitrate)
    if why:
        raise GatewayError(f"--bitrate {why}")
    return int(bitrate)


def _check_tolerance(args: argparse.Namespace) -> None:
    _bitrate(args)  # a bad -b/--bitrate is refused before the bus is opened
    if not (math.isfinite(args.cycle_tolerance) and 0 < args.cycle_tolerance < 1):
        raise GatewayError("--cycle-tolerance must be a fraction between 0 and 1, got "
                           f"{args.cycle_tolerance}")
    if not (math.isfinite(args.jitter_limit) and args.jitter_limit > 0):
        raise GatewayError(f"--jitter-limit must be a positive fraction of the cycle, got "
                           f"{args.jitter_limit}")
    if not (math.isfinite(args.timeout_cycles) and args.timeout_cycles >= 1):
        raise GatewayError(f"--timeout-cycles must be >= 1, got {args.timeout_cycles}")


def _add_tolerance_argument(p: argparse.ArgumentParser, timeout: bool = True) -> None:
    from .check import CYCLE_TOLERANCE, JITTER_LIMIT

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


def _cmd_run(args: argparse.Namespace) -> int:
    _check_run_args(args)
    _check_tolerance(args)
    if args.arm and args.dry_run:
        raise GatewayError("--arm and --dry-run exclude each other")
    _check_seconds("--preflight", args.preflight_s, zero=True, most=MAX_LISTEN_S)
    codec = _codec(args)  # the DBC or profile is checked before the bus is opened
    _check_run_duration(args, codec)
    stop = _stop_on_signals()
    bus = open_bus(args)
    try:
        if not args.arm:
            print("not armed: a dry run, nothing is sent (--arm to send valve commands)")
        checked = None
        if args.arm and args.preflight_s > 0:
            checked = _check_bus(args, args.preflight_s, bus)
            if not checked.ok:
                print("error: the pre-flight check failed: not armed, nothing was sent",
                      file=sys.stderr)
                return 1
        report, _ = run_gateway(bus, codec, _settings(args), stop, preflight=checked,
                                progress=_show_progress)
        _print_result(report)
    finally:
        bus.shutdown()
    return 1 if report["error"] else 0


def _cmd_demo(args: argparse.Namespace) -> int:
    _check_run_args(args)
    fmt = args.log_format if args.log_format.startswith(".") else f".{args.log_format}"
    why = _log_format_problem(f"traffic{fmt}") if "/" not in fmt else "not a suffix"
    if why:
        raise GatewayError(f"--log-format {args.log_format}: {why}")
    args.dbc = None
    codec = _codec(args)
    # The emulator impersonates the profile's machine (its frames as the profile maps
    # them; the CiA 408 valve and the J1939 machine as the emulator's own devices).
    plant_profile = str(args.profile) if args.profile else None
    _check_run_duration(args, codec)
    _bitrate(args)  # the gateway's report judges the load against it
    out = Path(args.out)
    if out.exists() and not out.is_dir():
        raise GatewayError(f"--out {out}: not a folder")
    out.mkdir(parents=True, exist_ok=True)  # the one output folder that is created
    args.log = str(out / f"traffic{fmt}")
    args.report = str(out / "report.json")
    args.plot = str(out / "demo.png")
    stop = _stop_on_signals()
    report, _ = run_demo(codec, _settings(args), stop, args.mode, args.sensing, args.channel,
                         plant_profile, progress=_show_progress)
    _print_result(report)
    print(f"wrote {args.log}, {args.report}, {args.plot}")
    return 1 if report["error"] else 0


def _cmd_check(args: argparse.Namespace) -> int:
    _check_seconds("--duration", args.duration, most=MAX_LISTEN_S)
    _check_tolerance(args)
    result = _check_bus(args, args.duration)
    if args.json:
        Path(args.json).parent.mkdir(parents=True, exist_ok=True)
        Path(args.json).write_text(json.dumps(result.as_dict(), indent=2) + "\n")
    return 0 if result.ok else 1


def _cmd_stop(args: argparse.Namespace) -> int:
    from .codec import GatewayCodec, load_dbc

    codec = GatewayCodec(load_dbc(args.dbc))
    if codec.stop_request is not None:  # the reasons the DBC's StopRequest.Reason takes
        sig = codec.stop_request.get_signal_by_name("Reason")
        if sig.choices:
            if args.reason not in {int(k) for k in sig.choices}:
                table = ", ".join(f"{int(k)} {v}" for k, v in sig.choices.items())
                raise GatewayError(f"--reason {args.reason}: not in the DBC's table of "
                                   f"StopRequest.Reason ({table})")
        else:
            lo = 0 if sig.minimum is None else sig.minimum
            hi = min(255 if sig.maximum is None else sig.maximum, 255)
            if not lo <= args.reason <= hi:
                raise GatewayError(f"--reason {args.reason}: outside the DBC's range of "
                                   f"StopRequest.Reason, {lo:g}..{hi:g}")
    data = codec.encode_stop_request(0, args.reason)
    bus = open_bus(args)
    try:
        bus.send(can.Message(arbitration_id=codec.stop_request.frame_id, data=data,
                             is_extended_id=False), timeout=1.0)
    except can.CanError as exc:
        raise BusError(f"cannot send the stop request: {exc}") from exc
    finally:
        bus.shutdown()
    print(f"sent StopRequest (0x{codec.stop_request.frame_id:03X}), reason {args.reason}")
    return 0


def _cmd_setpoint(args: argparse.Namespace) -> int:
    from .trajectory import setpoint_source

    codec = _codec(args)
    sm = codec.setpoint_input()
    value_at, length = setpoint_source(args.setpoint)
    duration = args.duration if args.duration is not None else length
    if duration is not None:
        _check_seconds("--duration", duration, zero=True, most=math.inf)
    unit = "rad/s" if sm.quantity == "setpoint_velocity" else "rad"
    stop = _stop_on_signals()
    bus = open_bus(args)
    try:
        print(f"sending {sm.message}.{sm.signal} ({unit}) every "
              f"{codec.cycle_s(codec.setpoint.frame_id) * 1e3:g} ms"
              f"{'' if duration is None else f' for {duration:g} s'}; Ctrl-C stops")
        sent, failed = send_setpoints(bus, codec, value_at, duration, stop)
    finally:
        bus.shutdown()
    print(f"sent {sent} setpoints" + (f", {failed} not sent (the bus refused them)"
                                      if failed else ""))
    return 0


def send_setpoints(bus: can.BusABC, codec: "GatewayCodec", value_at: Callable[[float], float],
                   duration_s: float | None, stop: threading.Event,
                   clock: Callable[[], float] = time.monotonic) -> tuple[int, int]:
    """Send the profile's setpoint message every cycle (its DBC's or profile's), on
    absolute deadlines from the start, ``value_at(t)`` at ``t`` s since the start,
    until ``duration_s`` (None: until ``stop``); the frames sent and those the bus
    refused (a full queue: counted, the next one tried on time)."""
    fid, cycle = codec.setpoint.frame_id, codec.cycle_s(codec.setpoint.frame_id)
    extended = codec.is_extended(fid)
    start, k, sent, failed = clock(), 0, 0, 0
    while not stop.is_set() and (duration_s is None or k * cycle <= duration_s + 1e-9):
        data = codec.encode_setpoint(k, value_at(k * cycle))
        try:
            bus.send(can.Message(arbitration_id=fid, data=data, is_extended_id=extended),
                     timeout=cycle)
            sent += 1
        except can.CanError as exc:
            failed += 1
            log.debug("setpoint %d not sent: %s", k, exc)
        k += 1
        delay = start + k * cycle - clock()
        if delay > 0:
            stop.wait(delay)
    return sent, failed


def _output_per_run(path: str, source: str, several: bool) -> Path:
    """``out.png`` for one run; ``out_<log>[_<run>].png`` beside it for several."""
    p = Path(path)
    if not several:
        return p
    tag = "".join(c if c.isalnum() or c in "-_" else "_" for c in source)
    return p.with_name(f"{p.stem}_{tag}{p.suffix}")


def _cmd_analyze(args: argparse.Namespace) -> int:
    from .analysis import LogResult, analyze_logs, markdown_report, table
    from .config import ConfigError

    missing = {p: f"no such log file: {p}" if not Path(p).exists() else f"{p}: not a file"
               for p in args.logs if not Path(p).is_file()}
    if missing and len(args.logs) == 1:
        raise ConfigError(missing[args.logs[0]])
    # Among several logs a missing one is a row with its error, as an unreadable one is.
    readable = [p for p in args.logs if p not in missing]
    bar = _progress("analyze")
    found = iter(analyze_logs(readable, args.dbc, args.config, args.jobs, args.scheduler, bar,
                              args.profile) if readable else [])
    results = [LogResult(p, error=missing[p]) if p in missing else next(found)
               for p in args.logs]
    if bar is not None:
        bar(1.0)
        sys.stderr.write("\n")
    failed = [r for r in results if r.error is not None]
    if len(failed) == len(results) == 1:
        raise GatewayError(failed[0].error)
    for r in failed:
        print(f"error: {r.error}", file=sys.stderr)
    print(table(results))
    analyses = [a for r in results for a in r.analyses]
    plots: dict[str, str] = {}
    if args.plot and analyses:
        from .plots import plot_analysis

        for a in analyses:
            out = _output_per_run(args.plot, a.source, len(analyses) > 1)
            plot_analysis(a, out)
            plots[a.source] = str(out)
    if args.json:
        doc = {"logs": [{"path": r.path, "error": r.error, "wall_time_s": r.wall_s,
                         "frames": r.frames, "truncated": r.truncated,
                         "runs": [a.summary() for a in r.analyses]}
                        for r in results]}
        _write("--json", args.json, json.dumps(doc, indent=2))
    if args.report:
        base = Path(args.report).resolve().parent
        rel = {k: os.path.relpath(Path(v).resolve(), base) for k, v in plots.items()}
        _write("--report", args.report, markdown_report(results, rel))
    return 1 if failed else 0


def _write(option: str, path: str, text: str) -> None:
    """Write an output file; a failure names the option and the file."""
    try:
        Path(path).write_text(text)
    except OSError as exc:
        raise GatewayError(f"{option} {path}: cannot write it: {exc.strerror or exc}") from exc


def _add_profile_argument(p: argparse.ArgumentParser) -> None:
    p.add_argument("--profile", default=None, metavar="TOML",
                   help="device profile: which messages and signals of which DBC carry "
                        "the angle, pressures and valve command (default: the project's "
                        "emulator, dbc/hydraulic_hil.profile.toml)")


def _add_reference_argument(p: argparse.ArgumentParser) -> None:
    p.add_argument("--reference", default=None, metavar="REF",
                   help="the reference to follow: cycle (the config's [trajectory] "
                        "point-to-point cycle, the default), sine:CENTER_RAD,AMPLITUDE_RAD,"
                        "FREQUENCY_HZ, a CSV file of setpoints (rows t_s,angle_rad; "
                        "steps allowed: shaped to what the valve can drive), or bus (run, "
                        "demo: the profile's setpoint message, as gateway setpoint sends "
                        "it; a silent source holds); every reference starts where the "
                        "boom stands")


def _add_run_arguments(p: argparse.ArgumentParser) -> None:
    p.add_argument("--controller", default="diarc",
                   help=f"{' or '.join(CONTROLLERS)} (default: diarc)")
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
    _add_reference_argument(p)
    realtime.add_arguments(p)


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
    _add_reference_argument(p)
    p.add_argument("--plant", default=DEFAULT_PLANT,
                   help=f"plant factory as module:callable (default: {DEFAULT_PLANT})")
    p.add_argument("--json", help="write the result as JSON to this file")
    p.add_argument("--plot", help="write a figure (PNG, SVG, PDF) to this file")
    p.set_defaults(func=_cmd_simulate)

    r = sub.add_parser("run", help="run the controller on a CAN bus",
                       description="Event-driven DIARC/DARC on a CAN bus: decode the sensor "
                                   "frames, check them, compute, encode and send the valve "
                                   "command; log traffic and report loop timing.")
    can.cli.add_bus_arguments(r)
    _add_run_arguments(r)
    r.add_argument("--dbc", default=None, help="DBC file (default: the project's)")
    _add_profile_argument(r)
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
    _add_tolerance_argument(r, timeout=False)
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
    r.set_defaults(func=_cmd_run)

    c = sub.add_parser("check", help="pre-flight check of a bus before arming",
                       description="Listen to the bus (sending nothing) and judge it "
                                   "against the DBC: the interface's state and bitrate "
                                   "(SocketCAN), bus load, each message's cycle time and "
                                   "jitter, length, counter and CRC, unknown frames; on "
                                   "a J1939 DBC frames matched by PGN and source address, "
                                   "the address claims heard, unknown PGNs. Exit "
                                   "0 when all the gateway needs is there and healthy, 1 "
                                   "when not, 2 on a usage or bus error.")
    can.cli.add_bus_arguments(c)
    c.add_argument("--dbc", default=None, help="DBC file (default: the project's)")
    _add_profile_argument(c)
    c.add_argument("--duration", type=float, default=2.0,
                   help="seconds to listen (default 2)")
    _add_tolerance_argument(c)
    c.add_argument("--json", help="write the result as JSON to this file")
    c.set_defaults(func=_cmd_check)

    st = sub.add_parser("stop", help="ask a running gateway to stop (a StopRequest frame)",
                        description="Send the DBC's StopRequest once: a gateway on the bus "
                                    "sends the stop command (valve to null) and ends.")
    can.cli.add_bus_arguments(st)
    st.add_argument("--dbc", default=None, help="DBC file (default: the project's)")
    st.add_argument("--reason", type=int, default=0,
                    help="0 operator (default), 1 emergency stop, 2 supervisor")
    st.set_defaults(func=_cmd_stop)

    sp = sub.add_parser("setpoint", help="send setpoints for a gateway run --reference bus",
                        description="Send the profile's setpoint message (the project's: "
                                    "Setpoint.SetpointAngle) every cycle of it, as an "
                                    "operator's panel or a planner would: a gateway run "
                                    "with --reference bus follows it, shaped to what the "
                                    "valve can drive, and holds where this stops.")
    can.cli.add_bus_arguments(sp)
    _add_profile_argument(sp)
    sp.add_argument("--dbc", default=None, help="DBC file (default: the profile's, or the "
                                                "project's)")
    sp.add_argument("setpoint", metavar="SETPOINT",
                    help="a number (rad, or rad/s where the profile maps a velocity "
                         "demand), sine:CENTER,AMPLITUDE,FREQUENCY_HZ, or a CSV file of rows "
                         "t_s,value")
    sp.add_argument("--duration", type=float, default=None, metavar="S",
                    help="seconds to send (default: a file's length, else until Ctrl-C)")
    sp.set_defaults(func=_cmd_setpoint)

    d = sub.add_parser("demo", help="gateway and plant emulator together, in one command",
                       description="Start the plant emulator on vcan0 as a separate process "
                                   "if vcan0 is up, else both on python-can's in-process "
                                   "virtual bus; run the gateway; print a summary and write "
                                   "the traffic log, report and plot.")
    _add_run_arguments(d)
    _add_profile_argument(d)
    d.add_argument("--mode", choices=("realtime", "lockstep"), default="realtime",
                   help="the plant emulator's clock (default: realtime)")
    d.add_argument("--sensing", default="dbc", choices=("ideal", "realistic", "dbc"),
                   help="the emulator's sensors (default: dbc)")
    d.add_argument("--channel", default="vcan0",
                   help="SocketCAN channel to use if up (default: vcan0)")
    d.add_argument("--bitrate", type=int, default=None, metavar="BPS",
                   help="give every frame its time on the wire at this bitrate (bit/s: "
                        "stuff bits, arbitration by ID, a queue past 100 %% load; the "
                        "emulator models the bus); report.json's bus shows the load "
                        "(default: instant frames)")
    d.add_argument("--out", default="out/demo", help="output folder (default: out/demo)")
    d.add_argument("--log-format", default=".blf", help="traffic log suffix (default .blf)")
    d.set_defaults(func=_cmd_demo)

    a = sub.add_parser("analyze", help="estimate the plant's parameters from CAN logs",
                       description="Read CAN logs (any format python-can reads, by suffix: "
                                   ".blf .asc .log .csv .trc .mf4, and .gz of the text "
                                   "ones), rebuild the loop's samples with the DBC, replay "
                                   "the online estimator and fit the parameters by bounded "
                                   "batch least squares, with uncertainties.")
    a.add_argument("logs", nargs="+", metavar="LOG", help="log files")
    a.add_argument("--dbc", default=None, help="DBC file (default: the project's)")
    _add_profile_argument(a)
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
    a.set_defaults(func=_cmd_analyze)
    sweep.add_parser(sub)
    monitor.add_parser(sub)
    return parser


def main(argv: Sequence[str] | None = None) -> int:
    """The command line: exit 0 (1: a command's verdict), 2 with one ``error: ...`` line
    for an input the user can fix, 130 with ``error: interrupted`` for Ctrl-C at any
    moment (while the parser is built, the run, the output written)."""
    try:
        return _main(argv)
    except KeyboardInterrupt:
        print("error: interrupted", file=sys.stderr)
        return 130


def _main(argv: Sequence[str] | None) -> int:
    parser = build_parser()
    args = parser.parse_args(argv)
    handlers = {sig: signal.getsignal(sig) for sig in (signal.SIGINT, signal.SIGTERM)}
    try:
        _check_outputs(args)  # before anything runs: nothing is written on bad input
        if hasattr(args, "dbc"):
            _check_dbc_file(args.dbc)
        return args.func(args)
    except (GatewayError, ValueError, OSError) as exc:
        if args.debug:
            raise
        print(f"error: {_one_line(str(exc))}", file=sys.stderr)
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
