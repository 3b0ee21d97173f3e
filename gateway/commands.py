"""What each ``gateway`` command does, once :mod:`gateway.cli` has parsed its arguments:
``cmd_simulate``, ``cmd_run``, ``cmd_check``, ``cmd_stop``, ``cmd_setpoint``,
``cmd_demo``, ``cmd_analyze``, ``cmd_sweep`` and ``cmd_monitor`` (their work in
:mod:`gateway.sweep` and :mod:`gateway.monitor`, imported when they run).

Errors the user can fix raise :class:`~gateway.config.GatewayError` (or ``ValueError``,
``OSError``): the command line prints them as one line, ``error: ...``.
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
from typing import TYPE_CHECKING, Callable

try:  # seconds on a slow machine (python-can, numpy, numba): Ctrl-C meanwhile is clean
    import can
    import can.cli
    from hydraulic_hil_dbc import realtime
    from hydraulic_hil_dbc.wire import bitrate_problem

    from .cli import (MAX_LISTEN_S, MAX_REFRESH_HZ, Progress, check_plot_path,
                      check_seconds, log_format_problem)
    from .config import CONTROLLERS, GatewayError, config_for_machine, load_config
    from .node import GatewayOptions
    from .session import (BusError, RunSettings, cycles_ms as session_cycles_ms, open_bus,
                          run_demo, run_gateway)
    from .simulate import load_plant_factory, make_plant, simulate
    from .trajectory import StreamSpec, parse_reference
except KeyboardInterrupt:
    sys.stderr.write("error: interrupted\n")
    raise SystemExit(130) from None

log = logging.getLogger(__name__)

if TYPE_CHECKING:
    from .check import CheckResult, LinkInfo
    from .codec import GatewayCodec
    from .node import GatewayNode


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


def cmd_simulate(args: argparse.Namespace) -> int:
    check_plot_path(args.plot)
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
        bar = Progress(f"{name:6s}")
        run = simulate(cfg, name, plant, args.duration, args.sensing, bar, reference)
        bar.done()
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
    check_seconds("--duration", args.duration, most=math.inf)  # bounds: _check_run_duration
    if not (math.isfinite(args.timeout_cycles) and args.timeout_cycles >= 1):
        raise GatewayError(f"--timeout-cycles must be >= 1, got {args.timeout_cycles}")
    check_seconds("--give-up", args.give_up, zero=True)
    realtime.check(realtime.request_from(args))


def _stop_on_signals() -> threading.Event:
    stop = threading.Event()
    for sig in (signal.SIGINT, signal.SIGTERM):
        signal.signal(sig, lambda *_: stop.set())
    return stop


def codec_for(args: argparse.Namespace) -> "GatewayCodec":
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
        codec = codec_for(args)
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


def cmd_run(args: argparse.Namespace) -> int:
    _check_run_args(args)
    _check_tolerance(args)
    if args.arm and args.dry_run:
        raise GatewayError("--arm and --dry-run exclude each other")
    check_seconds("--preflight", args.preflight_s, zero=True, most=MAX_LISTEN_S)
    codec = codec_for(args)  # the DBC or profile is checked before the bus is opened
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


def cmd_demo(args: argparse.Namespace) -> int:
    _check_run_args(args)
    fmt = args.log_format if args.log_format.startswith(".") else f".{args.log_format}"
    why = log_format_problem(f"traffic{fmt}") if "/" not in fmt else "not a suffix"
    if why:
        raise GatewayError(f"--log-format {args.log_format}: {why}")
    args.dbc = None
    codec = codec_for(args)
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
    mode = args.mode if args.mode != "auto" else _demo_mode(args, codec)
    stop = _stop_on_signals()
    report, _ = run_demo(codec, _settings(args), stop, mode, args.sensing, args.channel,
                         plant_profile, progress=_show_progress)
    _print_result(report)
    print(f"wrote {args.log}, {args.report}, {args.plot}")
    return 1 if report["error"] else 0


#: ``gateway demo --mode auto``'s probe: seconds of it, and the CPU it spins a cycle as a
#: share of the period: half, more than the demo's own (the gateway, the plant and the
#: traffic log's writer in one interpreter), which a CPU shared with other work serves
#: in time only while it is not contended. Here, three probes each: quiet 0-0.8 % of
#: cycles late; beside two CPU hogs 66-96 % (a fifth of the period: 0.2-32 %, and the
#: demo then starved at 6.4 % deadline misses).
DEMO_PROBE_S = 1.0
DEMO_PROBE_WORK_SHARE = 0.5


def _demo_mode(args: argparse.Namespace, codec: "GatewayCodec") -> str:
    """``--mode auto``: realtime where a probe of this machine (on the CPU the demo runs
    on) holds the loop's period, else lockstep, with the line that says why."""
    period = codec.cycle_s(codec.encoder.frame_id)
    cpu = realtime.choose_cpu(getattr(args, "cpu", None), os.sched_getaffinity(0))
    with realtime.pinned(cpu):
        probe = realtime.probe_deadlines(period, DEMO_PROBE_S, DEMO_PROBE_WORK_SHARE * period)
    load = os.getloadavg()[0]
    if probe.holds:
        return "realtime"
    print(f"this machine is busy (load {load:.1f} on {os.cpu_count()} CPUs): "
          f"{100 * probe.late_share:.0f} % of a {period * 1e3:g} ms loop's cycles started "
          f"late in a {DEMO_PROBE_S:g} s probe (up to {probe.latest_s * 1e3:.0f} ms), so the "
          "plant runs in lockstep: it waits for each command, no deadline to miss "
          "(--mode realtime to run it on the clock anyway)", flush=True)
    return "lockstep"


def cmd_check(args: argparse.Namespace) -> int:
    check_seconds("--duration", args.duration, most=MAX_LISTEN_S)
    _check_tolerance(args)
    result = _check_bus(args, args.duration)
    if args.json:
        Path(args.json).parent.mkdir(parents=True, exist_ok=True)
        Path(args.json).write_text(json.dumps(result.as_dict(), indent=2) + "\n")
    return 0 if result.ok else 1


def cmd_stop(args: argparse.Namespace) -> int:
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


def cmd_setpoint(args: argparse.Namespace) -> int:
    from .trajectory import setpoint_source

    codec = codec_for(args)
    sm = codec.setpoint_input()
    value_at, length = setpoint_source(args.setpoint)
    duration = args.duration if args.duration is not None else length
    if duration is not None:
        check_seconds("--duration", duration, zero=True, most=math.inf)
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


def cmd_analyze(args: argparse.Namespace) -> int:
    from .analysis import LogResult, analyze_logs, markdown_report, table
    from .config import ConfigError

    missing = {p: f"no such log file: {p}" if not Path(p).exists() else f"{p}: not a file"
               for p in args.logs if not Path(p).is_file()}
    if missing and len(args.logs) == 1:
        raise ConfigError(missing[args.logs[0]])
    # Among several logs a missing one is a row with its error, as an unreadable one is.
    readable = [p for p in args.logs if p not in missing]
    bar = Progress("analyze")
    found = iter(analyze_logs(readable, args.dbc, args.config, args.jobs, args.scheduler, bar,
                              args.profile) if readable else [])
    results = [LogResult(p, error=missing[p]) if p in missing else next(found)
               for p in args.logs]
    bar.done()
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


def cmd_sweep(args: argparse.Namespace) -> int:
    """``gateway sweep``: errors the user can fix raise :class:`GatewayError` (for
    ``gateway``'s one-line ``error: ...`` and exit code 2)."""
    from .sweep import load_spec, points, run_sweep, table, to_json, with_duration
    from .sweep import plot as plot_sweep

    spec = load_spec(args.spec)
    if args.duration is not None:
        spec = with_duration(spec, args.duration)
    bar = None if args.quiet else Progress(f"sweep {len(points(spec))} points")
    result = run_sweep(spec, args.jobs, args.scheduler, bar)
    if bar is not None:
        bar.done()
    if result.rows and len(result.failed) == len(result.rows):
        raise GatewayError(f"every point failed: {result.rows[0].error}")
    if not args.quiet:
        print(table(result))
    if args.json:
        Path(args.json).parent.mkdir(parents=True, exist_ok=True)
        Path(args.json).write_text(json.dumps(to_json(result), indent=2) + "\n")
    if args.plot:
        plot_sweep(result, args.plot)
    if result.failed:
        print(f"error: {len(result.failed)} of {len(result.rows)} points failed",
              file=sys.stderr)
        return 1
    return 0


def _check_monitor_args(args: argparse.Namespace) -> None:
    def positive(name: str, v: float, most: float) -> None:
        if not (math.isfinite(v) and v > 0):
            raise GatewayError(f"--{name} must be a positive number, got {v}")
        if v > most:
            raise GatewayError(f"--{name} must be at most {most:g}, got {v:g}")

    check_seconds("--duration", args.duration)
    positive("speed", args.speed, 1e6)
    positive("refresh", args.refresh, MAX_REFRESH_HZ)
    positive("stale-cycles", args.stale_cycles, 1e6)
    if not 0 <= args.nice <= 19:
        raise GatewayError(f"--nice must be 0..19 (a lower priority only), got {args.nice}")
    if args.replay and getattr(args, "interface", None):
        raise GatewayError("--replay reads a log: give no bus (-i/-c) with it")
    if args.json and not args.once:
        raise GatewayError("--json needs --once")


def _source_label(args: argparse.Namespace, short: bool = False) -> str:
    if args.replay:
        name = Path(args.replay).name if short else args.replay
        return f"replay {name}" + (f" x{args.speed:g}" if args.speed != 1 else "")
    where = " ".join(str(v) for v in (getattr(args, "interface", None),
                                      getattr(args, "channel", None)) if v)
    return f"bus {where}" if where else "bus"


def cmd_monitor(args: argparse.Namespace) -> int:
    """``gateway monitor``: the live view (:mod:`gateway.monitor_app`), or one snapshot."""
    from .monitor import Feed, MonitorState, check_log, format_snapshot

    _check_monitor_args(args)
    if args.nice > 0:
        try:
            os.nice(args.nice)
        except OSError:  # not allowed here: run at the priority given
            pass
    codec = codec_for(args)
    state = MonitorState(codec, stale_cycles=args.stale_cycles)
    run_app = None
    if not args.once:
        if not (sys.stdin.isatty() and sys.__stderr__.isatty()):  # Textual draws on stderr
            raise GatewayError("the live view needs a terminal: use --once for a text snapshot")
        try:
            from .monitor_app import run_app
        except ImportError as exc:
            raise GatewayError(f"the live view needs Textual ({exc}): pip install "
                               "'hydraulic-hil[monitor]', or use --once") from exc
    if args.replay:
        check_log(args.replay)
    bus = None if args.replay else open_bus(args)
    feed = Feed(state, bus=bus, replay=args.replay, speed=args.speed)
    try:
        feed.start()
        if run_app is not None:
            run_app(feed, _source_label(args, short=True), args.refresh, args.duration)
            return 0
        # A replay without --duration: to its end (a bus: 2 s).
        wait_s = args.duration if args.duration is not None else \
            math.inf if args.replay else 2.0
        end = time.monotonic() + wait_s
        print(f"gateway monitor: listening to the {_source_label(args)} "
              + (f"for {wait_s:g} s" if math.isfinite(wait_s) else "to its end"),
              file=sys.stderr, flush=True)  # started: for a script that starts the loop now
        while time.monotonic() < end and not feed.done.wait(0.05):
            pass
        snap = feed.snapshot()
    finally:
        feed.stop()
        if bus is not None:
            bus.shutdown()
    print(format_snapshot(snap, _source_label(args)))
    if feed.error:
        print(f"error: {feed.error}", file=sys.stderr)
    if args.json:
        Path(args.json).parent.mkdir(parents=True, exist_ok=True)
        Path(args.json).write_text(json.dumps(snap.as_dict(), indent=2) + "\n")
    if feed.error and not snap.frames:
        raise GatewayError(feed.error)
    return 0 if snap.frames else 1
