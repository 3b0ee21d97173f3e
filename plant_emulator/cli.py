"""``plant-emulator`` command line: ``open-loop`` runs the plant alone on a command file.

Errors the user can fix print one line, ``error: ...``, and exit with code 2; ``--debug``
shows the traceback instead.
"""

from __future__ import annotations

import argparse
import csv
import math
import os
import signal
import sys
import textwrap
import threading
import time
from pathlib import Path
from typing import TYPE_CHECKING, Any, Sequence

# Light imports only up here: python-can, numpy and the plant (numba) take seconds to
# import and compile on a slow machine, and main() catches SIGINT/SIGTERM before them.
try:  # Ctrl-C while these import: one line, not a traceback
    from hydraulic_hil_dbc import binary_dbc_problem, one_line, realtime

    from . import __version__
    from .params import PRESET_DIR, PlantEmulatorError, load_params
except KeyboardInterrupt:
    sys.stderr.write("error: interrupted\n")
    raise SystemExit(130) from None

if TYPE_CHECKING:
    import can
    import numpy as np

    from .dynamics import Plant

#: The longest ``run --duration``, ``--lockstep-timeout`` and an open-loop command
#: file may span (s): beyond it a deadline no longer fits the machine's clock.
MAX_TIME_S = 1e6


class InputError(PlantEmulatorError, ValueError):
    """An input file is malformed."""


def read_command_csv(path: str | Path) -> tuple[np.ndarray, np.ndarray]:
    """Read ``t,u`` rows (s, V): strictly increasing times starting at 0.

    Raises
    ------
    InputError
        Naming the file and line of the first problem.
    """
    try:
        fh = open(path, newline="")
    except OSError as exc:
        raise InputError(f"cannot read {path}: {exc.strerror}") from exc
    try:
        with fh:
            return _parse_command_rows(csv.reader(fh), path)
    except UnicodeDecodeError as exc:
        raise InputError(f"{path}: not a text file ({exc.reason})") from None
    except csv.Error as exc:
        raise InputError(f"{path}: malformed CSV: {exc}") from None


def _parse_command_rows(reader: Any, path: str | Path) -> tuple[np.ndarray, np.ndarray]:
    times: list[float] = []
    commands: list[float] = []
    header = next(reader, None)
    if header is None or [h.strip() for h in header] != ["t", "u"]:
        raise InputError(f"{path}:1: header must be 't,u', got {','.join(header or [])!r}")
    for row in reader:
        line = reader.line_num
        if not row or all(not c.strip() for c in row):
            continue
        if len(row) != 2:
            raise InputError(f"{path}:{line}: expected 2 columns t,u, got {len(row)}")
        try:
            t, u = float(row[0]), float(row[1])
        except ValueError:
            raise InputError(f"{path}:{line}: not a number: {','.join(row)!r}") from None
        if not (math.isfinite(t) and math.isfinite(u)):
            raise InputError(f"{path}:{line}: t and u must be finite")
        if not times and t != 0.0:
            raise InputError(f"{path}:{line}: the first row must be at t = 0, got {t}")
        if times and t <= times[-1]:
            raise InputError(f"{path}:{line}: t must increase, got {t} after {times[-1]}")
        times.append(t)
        commands.append(u)
    if not times:
        raise InputError(f"{path}: no data rows")
    if times[-1] > MAX_TIME_S:
        raise InputError(f"{path}: t must be at most {MAX_TIME_S:g} s, got {times[-1]:g}")
    import numpy as np

    return np.array(times), np.array(commands)


def run_open_loop(plant: Plant, t: np.ndarray, u: np.ndarray) -> np.ndarray:
    """State at each input time; ``u[i]`` is held from ``t[i]`` to ``t[i+1]``.

    Returns an array with columns ``t, angle_rad, velocity_rad_s, p1_pa, p2_pa``.
    """
    import numpy as np

    out = np.empty((len(t), 5))
    for i in range(len(t)):
        if i > 0:
            plant.advance(u[i - 1], t[i] - t[i - 1])
        out[i] = (t[i], *plant.x[:4])
    return out


def _command_range() -> tuple[float, float]:
    """The valve command's range (V): the DBC's ValveCommand.Command (a CiA 408 valve's
    setpoint: +-100 % = +-10 V)."""
    from .codec import load_dbc

    try:
        sig = load_dbc().get_message_by_name("ValveCommand").get_signal_by_name("Command")
    except KeyError:
        return -10.0, 10.0
    return (-10.0 if sig.minimum is None else sig.minimum,
            10.0 if sig.maximum is None else sig.maximum)


def _cmd_open_loop(args: argparse.Namespace) -> int:
    from .dynamics import Plant

    params = load_params(args.params)
    t, u = read_command_csv(args.input)
    lo, hi = _command_range()
    outside = (u < lo - 1e-9) | (u > hi + 1e-9)
    if outside.any():
        i = int(outside.argmax())
        raise InputError(f"{args.input}: u = {u[i]:g} V at t = {t[i]:g} s is outside the "
                         f"valve command's range, {lo:g}..{hi:g} V (the DBC's "
                         "ValveCommand.Command)")
    states = run_open_loop(Plant.at_rest(params), t, u)
    with open(args.output, "w", newline="") as fh:
        w = csv.writer(fh)
        w.writerow(["t", "angle_rad", "velocity_rad_s", "p1_pa", "p2_pa"])
        for row in states:
            w.writerow([f"{row[0]:.9g}"] + [f"{v:.12g}" for v in row[1:]])
    print(f"{len(states)} states written to {args.output}")
    return 0


def wire_bitrate(args: argparse.Namespace) -> int | None:
    """The bitrate to give every frame its time on the wire at (python-can's
    ``-b/--bitrate``), or None: none given, or a real CAN controller, whose wire is real
    (a SocketCAN interface that is not virtual)."""
    bitrate = getattr(args, "bitrate", None)
    if bitrate is None:
        return None
    from hydraulic_hil_dbc.wire import bitrate_problem

    why = bitrate_problem(bitrate)
    if why:
        raise InputError(f"--bitrate {why}")
    channel = getattr(args, "channel", None)
    if getattr(args, "interface", None) == "socketcan" and channel and \
            "/virtual/" not in os.path.realpath(f"/sys/class/net/{channel}"):
        print(f"plant emulator: {channel} is a CAN controller: its bitrate is the wire's, "
              f"no wire time added", file=sys.stderr)
        return None
    return int(bitrate)


def open_bus(args: argparse.Namespace, **kwargs) -> can.BusABC:
    """The bus named by python-can's standard options, config file or environment."""
    from hydraulic_hil_dbc import can_bus  # python-can: imported once the run starts

    return can_bus.open_bus(args, BusError, **kwargs)


class BusError(PlantEmulatorError):
    """The CAN bus cannot be opened or used."""


class Interrupted(Exception):
    """SIGINT or SIGTERM came before the emulator's loop started."""

    def __init__(self, signum: int) -> None:
        super().__init__(signal.Signals(signum).name)
        self.signum = signum


class _Signals:
    """SIGINT and SIGTERM, caught from the first thing :func:`main` does: one that comes
    while the process still imports and compiles (seconds on a slow machine) is kept,
    and ``run`` ends where its loop would start; during the loop it ends the run."""

    def __init__(self) -> None:
        self.stop = threading.Event()
        self.received: int | None = None
        self._previous: dict[int, Any] = {}
        if threading.current_thread() is threading.main_thread():
            for sig in (signal.SIGINT, signal.SIGTERM):
                self._previous[sig] = signal.signal(sig, self._on_signal)

    def _on_signal(self, signum: int, _frame: Any) -> None:
        if self.received is None:
            self.received = signum
        self.stop.set()

    def check(self) -> None:
        """Raise :class:`Interrupted` if a signal came."""
        if self.received is not None:
            raise Interrupted(self.received)

    def restore(self) -> None:
        """The handlers from before (Ctrl-C interrupts as usual)."""
        for sig, handler in self._previous.items():
            if handler is not None:
                signal.signal(sig, handler)
        self._previous = {}


def _cmd_run(args: argparse.Namespace) -> int:
    import json

    from hydraulic_hil_dbc import j1939

    from .codec import plant_codec
    from .faults import Scenario, load_scenario, parse_fault
    from .node import BusDown, Emulator, EmulatorOptions
    from .sensors import make_plant

    signals = getattr(args, "signals", None) or _Signals()
    signals.check()  # a signal that came while this process imported: stop now
    for option, value in (("--duration", args.duration),
                          ("--lockstep-timeout", args.lockstep_timeout)):
        if value is not None and not (math.isfinite(value) and value > 0):
            raise InputError(f"{option} must be a positive number of seconds, got {value}")
        if value is not None and value > MAX_TIME_S:
            raise InputError(f"{option} must be at most {MAX_TIME_S:g} s, got {value:g}")
    if args.null_after < 1:
        raise InputError(f"--null-after must be >= 1 period, got {args.null_after}")
    if args.seed < 0:
        raise InputError(f"--seed must be >= 0, got {args.seed}")
    realtime.check(realtime.request_from(args))
    wire_bps = wire_bitrate(args)
    codec = plant_codec(args.dbc, getattr(args, "profile", None))
    paced = (codec.encoder.name, *((codec.valve_status.name,) if codec.valve_status else ()),
             *(("PlantTruth",) if codec.truth is not None else ()),
             *((codec.dm1.name,) if codec.dm1 is not None else ()))
    for name in paced:  # what it sends, paced
        if not codec.cycle_s(name):
            from hydraulic_hil_dbc import no_cycle_time

            raise InputError(f"{args.profile or args.dbc or 'the DBC'}: message {name} "
                             f"{no_cycle_time(codec.db.get_message_by_name(name))}")
    plant = make_plant(args.sensing, args.seed, args.params)
    scenario = load_scenario(args.faults) if args.faults else Scenario(seed=args.seed)
    scenario = Scenario(scenario.faults + tuple(parse_fault(f) for f in args.fault),
                        scenario.seed)
    options = EmulatorOptions(mode=args.mode, null_after_periods=args.null_after,
                              lockstep_timeout_s=args.lockstep_timeout, duration_s=args.duration,
                              wake_early_s=args.wake_early_us * 1e-6)
    stop = signals.stop  # SIGINT/SIGTERM end the loop (caught since main() started)
    # A valve listens to its command and the gateway's status only: on SocketCAN the
    # kernel drops the rest, so other traffic (a flood) costs this process nothing.
    # With wire time it must hear every frame: each one takes the wire.
    if getattr(args, "can_filters", None) is None and wire_bps is None and codec.j1939:
        # J1939, by PGN whatever the source and priority: the AVC, Address Claimed and
        # Request (PDU1: any destination).
        args.can_filters = [
            {"can_id": codec.avc_pgn << 8, "can_mask": 0x3FFFF00, "extended": True},
            *({"can_id": pgn << 8, "can_mask": 0x3FF0000, "extended": True}
              for pgn in (j1939.PGN_ADDRESS_CLAIMED, j1939.PGN_REQUEST))]
    elif getattr(args, "can_filters", None) is None and wire_bps is None:  # --filter wins
        ids = {codec.command.frame_id, codec.gateway_status_id} - {None}
        if codec.cia408:  # and the valve's NMT commands and SDO requests
            from .cia408 import DEFAULT_NODE_ID

            ids |= {0x000, 0x600 + DEFAULT_NODE_ID}
        args.can_filters = [{"can_id": fid, "extended": codec.is_extended(fid),
                             "can_mask": 0x1FFFFFFF if codec.is_extended(fid) else 0x7FF}
                            for fid in sorted(ids)]
    bus = open_bus(args)
    if wire_bps is not None:
        from .bus import WireTimeBus

        bus = WireTimeBus(bus, wire_bps)
    try:
        emulator = Emulator(bus, codec, plant, options, faults=scenario)
    except BaseException:  # a bad option: the bus closed all the same
        bus.shutdown()
        raise
    error = None
    try:
        signals.check()  # one that came while it started up: no loop at all
        devices = "" if not codec.j1939 else ", J1939 (" + ", ".join(
            f"{d.node} 0x{d.address:02X}" for d in emulator.j1939.devices.values()) + ")"
        print(f"plant emulator: {args.mode}, sensing {args.sensing}, "
              f"period {codec.sample_cycle_s * 1e3:g} ms, "
              f"{len(scenario.faults)} faults scheduled"
              f"{', valve CiA 408 (CANopen node 16)' if codec.cia408 else ''}{devices}",
              file=sys.stderr)
        rt = realtime.apply(realtime.request_from(args))  # the loop alone, not the start-up
        for warning in rt.warnings:
            print(f"warning: {warning}", file=sys.stderr)
        emulator.stats.realtime = rt.as_dict()
        steal0, t0 = realtime.steal_s(), time.monotonic()
        try:
            emulator.run(stop)
        finally:
            emulator.stats.realtime["host_steal_percent"] = realtime.steal_percent(
                steal0, realtime.steal_s(), time.monotonic() - t0)
    except BusDown as exc:
        error = exc
    finally:
        bus.shutdown()
    doc = emulator.stats.as_dict()
    if wire_bps is not None:
        doc["wire"] = bus.stats.as_dict()
    print(json.dumps(doc))
    if args.stats_json:
        Path(args.stats_json).write_text(json.dumps(doc, indent=2) + "\n")
    if error is not None:
        print(f"error: {error}", file=sys.stderr)
        return 1
    return 0


def build_parser(only: str | None = None) -> argparse.ArgumentParser:
    """The ``plant-emulator`` parser: both subcommands with their arguments, or
    (``only``, the one a command line names, ``""`` for none) that one's only, so that
    ``--help`` imports no more than it shows (python-can's bus arguments for ``run``)."""
    presets = ", ".join(sorted(p.stem for p in PRESET_DIR.glob("*.toml")))
    parser = argparse.ArgumentParser(
        prog="plant-emulator",
        description="Valve-controlled hydraulic boom joint: the plant side of the HIL rig.",
        epilog="gateway demo starts it for you; plant-emulator COMMAND --help for each "
               "command's options and examples")
    parser.add_argument("--version", action="version", version=f"%(prog)s {__version__}")
    parser.add_argument("--debug", action="store_true", help="show tracebacks on errors")
    sub = parser.add_subparsers(dest="command", required=True, metavar="COMMAND")
    examples = argparse.RawDescriptionHelpFormatter
    p = sub.add_parser("open-loop", help="run the plant alone on a valve command file",
                       description=textwrap.fill(
                           "Integrate the plant on a CSV of valve commands (t,u in s,V; u "
                           "held until the next row) and write the state at every row's "
                           "time.", 88), formatter_class=examples,
                       epilog="examples:\n  plant-emulator open-loop --input u.csv --output "
                              "x.csv\n  plant-emulator open-loop --input u.csv --output x.csv "
                              "--params realistic")
    p.set_defaults(func=_cmd_open_loop)
    r = sub.add_parser("run", help="impersonate the valve and cylinder on a CAN bus",
                       description=textwrap.fill(
                           "Answer valve commands and send sensor frames at their DBC cycle "
                           "times until SIGINT/SIGTERM or --duration; where no -i/-c is "
                           "given, python-can takes the bus from CAN_INTERFACE and "
                           "CAN_CHANNEL or ~/.canrc.", 88),
                       formatter_class=examples,
                       epilog="examples:\n  plant-emulator run -i socketcan -c vcan0\n"
                              "  plant-emulator run -i socketcan -c vcan0 --mode lockstep "
                              "--params realistic --sensing realistic\n"
                              "  plant-emulator run -i socketcan -c vcan0 --fault "
                              "drift:pressure_a@5,value=2e4")
    r.set_defaults(func=_cmd_run)
    if only in (None, "open-loop"):
        p.add_argument("--input", required=True, help="CSV with columns t,u")
        p.add_argument("--output", required=True,
                       help="CSV with columns t,angle_rad,velocity_rad_s,p1_pa,p2_pa")
        p.add_argument("--params", default="default",
                       help=f"plant TOML file or preset name ({presets}; default: default)")
    if only in (None, "run"):
        _run_arguments(r, presets)
    return parser


def _run_arguments(r: argparse.ArgumentParser, presets: str) -> None:
    import can.cli

    can.cli.add_bus_arguments(r)
    for action in r._actions:  # python-can's -b/--bitrate: what the emulator makes of it
        if action.dest == "bitrate":
            action.help = ("bit/s of the bus; on the virtual bus, udp_multicast or vcan every "
                           "frame then takes its time on the wire (stuff bits, arbitration "
                           "by ID, a 10-frame transmit queue: ENOBUFS past it); a CAN "
                           "controller's wire is real already (default: instant frames)")
    r.add_argument("--mode", choices=("realtime", "lockstep"), default="realtime",
                   help="realtime: own absolute-deadline clock; lockstep: one period per "
                        "valve command (default: realtime)")
    r.add_argument("--sensing", default="dbc",
                   help="ideal, realistic or dbc (noise-free; default: dbc)")
    r.add_argument("--seed", type=int, default=0, help="sensor noise seed (default 0)")
    r.add_argument("--params", default="default", help=f"plant TOML file or preset ({presets})")
    r.add_argument("--duration", type=float, default=None,
                   help="simulated seconds to run (default: until stopped)")
    r.add_argument("--null-after", type=int, default=10,
                   help="periods without a valid command before the spool returns to null "
                        "(default 10)")
    r.add_argument("--lockstep-timeout", type=float, default=1.0,
                   help="wall seconds to wait for a command in lockstep (default 1)")
    r.add_argument("--profile", default=None, metavar="TOML",
                   help="device profile (as the gateway's --profile): impersonate that "
                        "machine's encoder, pressure transmitters and valve on its own DBC, "
                        "scaled, signed and protected as the profile maps them (with its "
                        "SYNC), the valve command read through its mapping")
    r.add_argument("--dbc", default=None,
                   help="DBC file (default: the project's; dbc/cia408_valve.dbc makes the "
                        "valve a CiA 408 CANopen node, 16; dbc/j1939_machine.dbc, or any "
                        "DBC with ProtocolType J1939, a J1939 machine: valve 0x30, angle "
                        "sensor 0x40, pressure transmitter 0x41, 29-bit frames, address "
                        "claims)")
    r.add_argument("--stats-json", help="write the final statistics to this file")
    r.add_argument("--faults", metavar="SCENARIO.toml",
                   help="fault injection scenario (TOML [[fault]] tables; see README); "
                        "kinds payload and load_torque change the plant's tip mass (kg) "
                        "and external torque (N m) over their window")
    r.add_argument("--fault", action="append", default=[], metavar="KIND[:TARGET][@T0[-T1]][,k=v]",
                   help="one fault, e.g. drop:sensors@2-4,rate=0.2 or payload@2-6,value=1.58 "
                        "(repeatable)")
    realtime.add_arguments(r)


def _check_inputs(args: argparse.Namespace) -> None:
    """Before anything runs: each output file's folder exists (none is created), a
    binary file as the DBC is named as such (the parser would quote its bytes)."""
    for attr, option in (("output", "--output"), ("stats_json", "--stats-json")):
        path = getattr(args, attr, None)
        if path and Path(path).is_dir():
            raise InputError(f"{option} {path}: is a folder, not a file")
        if path and not Path(path).parent.is_dir():
            raise InputError(f"{option} {path}: no folder {Path(path).parent} "
                             "(create it first)")
    dbc = getattr(args, "dbc", None) or (os.environ.get("HIL_DBC") if hasattr(args, "dbc")
                                         else None)
    if dbc and (why := binary_dbc_problem(dbc)):
        raise InputError(why)


def main(argv: Sequence[str] | None = None) -> int:
    try:
        signals = _Signals()  # the first thing: a signal while importing and compiling is kept
        try:
            return _main(argv, signals)
        finally:
            signals.restore()
    except KeyboardInterrupt:  # Ctrl-C before the handlers or after they are restored
        print("error: interrupted", file=sys.stderr)
        return 130


def _main(argv: Sequence[str] | None, signals: _Signals) -> int:
    argv = sys.argv[1:] if argv is None else list(argv)
    # The subcommand: the first word that is no option (the top-level ones take no value).
    args = build_parser(next((a for a in argv if not a.startswith("-")), "")).parse_args(argv)
    args.signals = signals
    if args.func is not _cmd_run:  # only run has a loop that a signal ends cleanly
        signals.restore()
    try:
        _check_inputs(args)
        from hydraulic_hil_dbc import announce_compiles

        announce_compiles(lambda line: print(line, file=sys.stderr, flush=True))
        signals.check()
        return args.func(args)
    except (PlantEmulatorError, OSError, ValueError) as exc:
        if args.debug:
            raise
        print(f"error: {one_line(str(exc))}", file=sys.stderr)
        return 2
    except Interrupted as exc:
        print(f"error: interrupted ({exc}) before the start", file=sys.stderr)
        return 128 + exc.signum
    except KeyboardInterrupt:
        print("error: interrupted", file=sys.stderr)
        return 130


if __name__ == "__main__":
    sys.exit(main())
