"""One run of the gateway on a bus, wired: what ``gateway run`` and ``gateway demo`` do
between parsing their options and printing the result.

:func:`run_gateway` builds the node (the configuration with the run's overrides, the
device profile's codec, the CiA 408 valve link, the traffic log), starts the peer once
the gateway is ready, applies real-time scheduling for the loop alone, runs the loop,
releases everything in order (the valve link after the last command, the traffic log
flushed and closed after any stop), judges the run (:func:`gateway.verdict.verdict`)
and writes the report and the plot. :func:`run_demo` runs it against the emulator: a
separate process on SocketCAN when the channel is up, else a thread on python-can's
in-process virtual bus. Both return the report; the command line prints it, a test
reads it in-process.
"""

from __future__ import annotations

import itertools
import json
import os
import signal
import subprocess
import sys
import threading
import time
from dataclasses import dataclass, field, replace
from pathlib import Path
from typing import TYPE_CHECKING, Any, Callable

import can
from hydraulic_hil_dbc import can_bus, realtime

from .config import GatewayError, load_config
from .node import BackgroundLogger, GatewayNode, GatewayOptions
from .simulate import load_plant_factory
from .verdict import verdict

if TYPE_CHECKING:
    from .check import CheckResult, LinkInfo
    from .codec import GatewayCodec

#: A text log's write buffer (bytes; some 20 s of the loop's traffic as text): far
#: larger than what arrives between two flushes, so the OS gets whole lines only and a
#: log cut off by SIGKILL still parses to its end.
TEXT_LOG_BUFFER_BYTES = 1 << 22


class BusError(GatewayError):
    """The CAN bus cannot be opened or used."""


@dataclass(frozen=True)
class RunSettings:
    """What one run of the loop is asked to do (``gateway run``'s options).

    ``config`` is a gateway TOML file or preset name; ``give_up_s`` replaces its
    ``[supervision] give_up_s`` and also bounds the wait for the first sample; ``log``,
    ``report`` and ``plot`` are the output files (None: not written); ``interface``,
    ``channel`` and ``bitrate_bps`` say which bus it is, for the report's bus load.
    """

    options: GatewayOptions = field(default_factory=GatewayOptions)
    config: str = "default"
    give_up_s: float | None = None
    log: str | None = None
    report: str | None = None
    plot: str | None = None
    realtime: realtime.RealtimeRequest = field(default_factory=realtime.RealtimeRequest)
    interface: str | None = None
    channel: str | None = None
    bitrate_bps: int | None = None


def open_bus(args: Any, **kwargs: Any) -> can.BusABC:
    """The bus named by python-can's standard options (an ``argparse.Namespace`` of
    ``can.cli``'s arguments), config file or environment."""
    return can_bus.open_bus(args, BusError, **kwargs)


def open_traffic_log(path: str | None) -> can.Listener | None:
    """python-can's logger for the file's suffix (.blf, .asc, .log, .csv, .mf4, ...),
    written from a background thread so that compression never stalls the loop."""
    if not path:
        return None
    Path(path).parent.mkdir(parents=True, exist_ok=True)
    try:
        writer_class = can.io.MESSAGE_WRITERS.get(Path(path).suffix.lower())
        if writer_class is not None and issubclass(writer_class, can.io.generic.TextIOMessageWriter):
            fh = open(path, "w", buffering=TEXT_LOG_BUFFER_BYTES, encoding="utf-8")
            return BackgroundLogger(writer_class(fh))
        return BackgroundLogger(can.Logger(path))
    except (ValueError, ImportError, OSError) as exc:
        raise GatewayError(f"cannot log to {path}: {exc}") from exc


def cycles_ms(codec: "GatewayCodec") -> dict[str, float]:
    """The cycle time (ms) of each message of the codec's DBC that has one, as the
    loop runs it (a device profile's override included)."""
    return {m.name: 1e3 * codec.cycle_s(m.frame_id) for m in codec.db.messages
            if codec.has_cycle(m.frame_id)}


def bus_report(settings: RunSettings, codec: "GatewayCodec",
               preflight: "CheckResult | None" = None) -> dict:
    """``report.json``'s ``bus``: the bitrate (the SocketCAN interface's, else the one
    given), what the DBC's periodic messages need of it (worst case) and the load the
    pre-flight check heard."""
    from .check import link_info, planned_messages
    from hydraulic_hil_dbc.wire import planned_load

    link: LinkInfo | None = preflight.link if preflight is not None else None
    if link is None and settings.interface == "socketcan" and settings.channel:
        link = link_info(settings.channel)
    bitrate = int(link.bitrate_bps) if link is not None and link.bitrate_bps \
        else settings.bitrate_bps
    plan = None if bitrate is None else \
        planned_load(planned_messages(codec.db, cycles_ms(codec)), bitrate)
    return {"bitrate_bps": bitrate,
            "planned_load": None if plan is None else plan.as_dict(),
            "preflight_load_percent": None if preflight is None else preflight.bus_load_percent,
            "preflight_bits_per_s": None if preflight is None else preflight.bits_per_s}


def _warn(message: str) -> None:
    print(f"warning: {message}", file=sys.stderr)


def run_gateway(bus: can.BusABC, codec: "GatewayCodec", settings: RunSettings,
                stop: threading.Event, start_peer: Callable[[], None] | None = None,
                preflight: "CheckResult | None" = None,
                wire: Callable[[], dict] | None = None,
                warn: Callable[[str], None] = _warn,
                progress: Callable[[GatewayNode], Callable[[], None] | None] | None = None
                ) -> tuple[dict, GatewayNode]:
    """Run the loop on ``bus`` until its duration has passed, ``stop`` is set or an
    error stops it; return the report (``verdict`` included) and the node.

    ``start_peer`` starts the plant once the gateway is ready; ``preflight`` is the
    pre-flight check's result, ``wire`` what a modelled wire carried (both for the
    report's ``bus``); ``warn`` gets each warning as one line; ``progress(node)``
    starts a progress display and returns the call that ends it.
    """
    cfg = load_config(settings.config)
    bus_info = bus_report(settings, codec, preflight)
    plan = bus_info["planned_load"]
    if plan is not None and not plan["fits"]:  # said before the loop, checked or not
        warn(f"the DBC's periodic messages need {plan['load_percent']:.0f} % of "
             f"{plan['bitrate_bps'] / 1e3:g} kbit/s (worst case): this loop does not fit "
             f"the bus")
    if settings.give_up_s is not None:
        cfg = replace(cfg, supervision=replace(cfg.supervision, give_up_s=settings.give_up_s))
    options = settings.options
    link = None
    if codec.profile.canopen is not None:
        from .cia408 import ValveLink

        link = ValveLink(bus, codec.profile.canopen)
    traffic = open_traffic_log(settings.log)
    try:
        node = GatewayNode(bus, codec, cfg, options, traffic, valve_link=link)
        if start_peer is not None:  # start the plant only now that the gateway is ready
            start_peer()  # (and before a CANopen valve's start, which needs it up)
        if link is not None and not options.dry_run:  # a dry run leaves the valve alone
            link.start()  # once the node is built (seconds on a slow machine)
        # Real-time scheduling last, for the loop alone: the start-up ran at normal
        # priority, and the threads started before (the traffic log's writer) stay there.
        rt = realtime.apply(replace(settings.realtime, busy_poll=options.busy_poll))
    except BaseException:
        if traffic is not None:
            traffic.stop()
        raise
    for w in rt.warnings:
        warn(w)
    if rt.busy_poll != options.busy_poll:
        node.opt = replace(node.opt, busy_poll=rt.busy_poll)
    shown = None if progress is None else progress(node)
    steal0, cpu0 = realtime.steal_s(), time.process_time()
    try:
        report = node.run(stop)
    finally:
        realtime.release(rt)
        if shown is not None:
            shown()
        if link is not None:
            link.stop()  # after the last command (DISABLED): NMT stop
        if traffic is not None:
            traffic.stop()  # flushes and closes: the file is complete after any clean stop
    wall_s = report["wall_time_s"]
    report["realtime"] = {**rt.as_dict(),
                          # the process's CPU time over the run (all its threads), in
                          # percent of one CPU: what the waiting strategy costs
                          "cpu_percent": 100.0 * (time.process_time() - cpu0) / wall_s
                          if wall_s > 0 else None,
                          "host_steal_percent": realtime.steal_percent(
                              steal0, realtime.steal_s(), wall_s)}
    report["bus"] = bus_info
    if wire is not None:  # what a modelled wire carried (plant_emulator.bus)
        bus_info["wire"] = wire()
    judged = verdict(report)
    report["verdict"] = {"cause": judged.cause.value, "line": judged.line, "hint": judged.hint}
    if settings.report:
        Path(settings.report).parent.mkdir(parents=True, exist_ok=True)
        Path(settings.report).write_text(json.dumps(report, indent=2) + "\n")
    if settings.plot:
        from .plots import plot_runs

        Path(settings.plot).parent.mkdir(parents=True, exist_ok=True)
        plot_runs([node.result(report["wall_time_s"])], settings.plot)
    return report, node


def run_demo(codec: "GatewayCodec", settings: RunSettings, stop: threading.Event,
             mode: str = "realtime", sensing: str = "dbc", channel: str = "vcan0",
             plant_profile: str | None = None, say: Callable[[str], None] = print,
             warn: Callable[[str], None] = _warn,
             progress: Callable[[GatewayNode], Callable[[], None] | None] | None = None
             ) -> tuple[dict, GatewayNode]:
    """The gateway against the plant emulator for ``settings.options.duration_s``.

    On SocketCAN when ``channel`` is up (the emulator a separate process, ``python -m
    plant_emulator run``), else on python-can's in-process virtual bus: the emulator a
    thread of this process, every thread of the run on one CPU (``--cpu``, else
    :func:`hydraulic_hil_dbc.realtime.choose_cpu`'s), ``--realtime`` dropped with a
    warning (the plant would starve). ``plant_profile`` is the device profile whose
    machine the emulator impersonates (``plant-emulator run --profile``; None: the
    project's); ``mode`` its clock (lockstep: the gateway told so, whatever the
    profile's frames say), ``sensing`` its sensors. ``say`` gets the line that tells
    which it is.
    """
    duration = settings.options.duration_s + 1.0
    rt = settings.realtime
    emulator_args = ["--mode", mode, "--duration", str(duration), "--sensing", sensing,
                     *(["--realtime", str(rt.priority)] if rt.priority else []),
                     *(["--bitrate", str(settings.bitrate_bps)] if settings.bitrate_bps
                       else []),
                     *(["--profile", plant_profile] if plant_profile else [])]
    if mode == "lockstep":
        settings = replace(settings, options=replace(settings.options, plant_lockstep=True))
    if can_bus.interface_down("socketcan", channel) is None:
        say(f"{channel} is up: plant emulator as a separate process on SocketCAN")
        settings = replace(settings, interface="socketcan", channel=channel)
        proc = subprocess.Popen([sys.executable, "-m", "plant_emulator", "run",
                                 "-i", "socketcan", "-c", channel, *emulator_args],
                                stdout=subprocess.DEVNULL)
        from argparse import Namespace

        bus = open_bus(Namespace(interface="socketcan", channel=channel))
        try:
            return run_gateway(bus, codec, settings, stop, warn=warn, progress=progress)
        finally:
            bus.shutdown()
            proc.send_signal(signal.SIGINT)
            try:
                proc.wait(timeout=10)
            except subprocess.TimeoutExpired:
                proc.kill()
    # Both nodes on one CPU (realtime.choose_cpu: one interpreter, so a second CPU
    # adds only the wake-up of an idle CPU at every frame handed over).
    cpu = realtime.choose_cpu(rt.cpu, os.sched_getaffinity(0))
    say(f"{channel} is not up: running both on python-can's in-process virtual bus, "
        f"on CPU {cpu}")
    if rt.priority:  # one interpreter: the plant would starve
        warn("--realtime ignored: on the in-process virtual bus the plant shares this "
             "process's interpreter (bring vcan0 up for two processes)")
    settings = replace(settings, realtime=realtime.RealtimeRequest())
    start = load_plant_factory("plant_emulator.node:start_in_thread")
    # Not ending in digits: an .mf4 log takes those as the bus number (one byte).
    virtual = f"hil-demo-{os.getpid()}-{next(_demos)}-virtual"
    plant_bus = can.Bus(interface="virtual", channel=virtual)
    wire = None
    if settings.bitrate_bps:  # the plant's side models the bus (plant_emulator.bus)
        plant_bus = wire = load_plant_factory("plant_emulator.bus:WireTimeBus")(
            plant_bus, settings.bitrate_bps)
    bus = can.Bus(interface="virtual", channel=virtual)
    peer: dict = {}

    def start_peer() -> None:
        peer["thread"], peer["stop"], _ = start(plant_bus, mode=mode, duration_s=duration,
                                                sensing=sensing, profile=plant_profile)

    try:
        # Every thread started inside on that CPU too: the plant's, the traffic log's
        # writer (its Python half contends for the lock; on a CPU of its own it missed
        # 0.5-8.5 % of 2 kHz deadlines here, against 0.35-0.40 % all on one).
        with realtime.pinned(cpu):
            return run_gateway(bus, codec, settings, stop, start_peer,
                               wire=None if wire is None else wire.stats.as_dict,
                               warn=warn, progress=progress)
    finally:
        if peer:
            peer["stop"].set()
            peer["thread"].join(timeout=5)
        bus.shutdown()
        plant_bus.shutdown()


_demos = itertools.count(1)  # each in-process demo on a virtual channel of its own
