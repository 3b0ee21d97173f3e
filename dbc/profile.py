"""Device profiles: where on a bus the gateway finds its inputs and puts its outputs.

A profile (TOML) maps each quantity the gateway reads or writes onto a signal of a
message of some DBC, with the unit the signal is in and a scale, offset and sign on top
of the DBC's own, and says which integrity check each mapped message has. The project's
emulator is one profile (``dbc/hydraulic_hil.profile.toml``); a real machine's encoder,
pressure transmitters and valve are another, with no code changed::

    [device]
    name = "boom on can0"
    dbc = "machine.dbc"        # relative to this file
    sync = "SYNC"              # optional: the message that starts each sample

    [messages.EncoderPos]      # one table a mapped message
    integrity = "counter"      # "e2e" | "counter" | "none"
    counter_signal = "Alive"   # for "counter"
    cycle_ms = 1.0             # when the DBC has no GenMsgCycleTime

    [inputs]
    angle = { message = "EncoderPos", signal = "Position", unit = "deg", sign = -1 }
    pressure_a = { message = "Transmitters", signal = "P1", unit = "bar" }
    pressure_b = { message = "Transmitters", signal = "P2", unit = "bar" }

    [outputs]
    valve_command = { message = "ValveSetpoint", signal = "Setpoint", unit = "%" }

An operator's setpoint for ``gateway run --reference bus`` is one more input, in a
message of its own with a cycle time (its timeout is cycles of it): ``setpoint_angle``
(an angle unit), or a joystick's ``setpoint_velocity`` (an angular velocity unit)::

    setpoint_velocity = { message = "Joystick", signal = "BoomLever", unit = "deg/s" }

A signal's value in SI units is ``sign * (scale * x + offset) * unit`` where ``x`` is the
DBC's physical value (raw times the DBC's factor plus its offset) and ``unit`` the
factor of the unit to SI (deg: pi/180 rad, bar: 1e5 Pa, %: 1 % of
``command_full_scale_v``); the valve command is mapped back by the inverse. Signs: a
positive angle lifts the boom, pressure A is the cap (piston) side, a positive command
extends the cylinder, as in :mod:`gateway.actuator`.

The valve command of most real valves is not a signed voltage: 0..100 % with 50 %
neutral, 4..20 mA with 12 mA neutral, 0..1000 per mille. Such a signal states its
neutral, and optionally its range, in the signal's own (DBC) unit::

    valve_command = { message = "Setpoint", signal = "Spool", unit = "%", neutral = 50 }
    valve_command = { message = "Drive", signal = "Current", unit = "mA",
                      neutral = 12, min = 4, max = 20 }

The command is then linear about the neutral: ``x = neutral + sign * u / full_scale *
half`` with ``half = min(max - neutral, neutral - min)``, so the full command
(``+-command_full_scale_v``) reaches the nearer end of the range both ways (``min``
and ``max`` default to the DBC's range, else to what the signal's bits hold). Every
mapping is checked when loaded against what the signal can carry, its bits and its
DBC range together (:func:`raw_range`): one that cannot carry the full command both
ways, to one resolution step, is refused with the numbers; at run time every output is
saturated to what its signal holds, never wrapped. The mode values and the source
counter must be values their signals hold exactly.

Integrity: ``e2e`` is the project's E2E profile (CRC-8 in byte 0, 4-bit alive counter in
byte 1, 8-byte frames; see :mod:`gateway.codec`); ``counter`` an alive counter signal of
at least 4 bits, checked modulo 16; ``none`` no check, for which the sample messages
(angle and pressures) need a ``sync`` message: their samples are then numbered by the
SYNC frames (the CANopen way: every device answers the same SYNC).

A J1939 machine (a DBC with ``BA_ "ProtocolType" "J1939"``) adds a ``[j1939]`` table:
the gateway's NAME and preferred address, which it claims at start (J1939-81), and the
auxiliary valve it drives with ISO 11783-7's AVC (``dbc/j1939_machine.profile.toml``)::

    [j1939]
    address = 0x80             # preferred source address (default: the DBC's GATEWAY node)
    identity_number = 0x0CAFE  # the NAME's fields (hydraulic_hil_dbc.j1939.Name)
    manufacturer_code = 0x7FF
    valve = 0                  # auxiliary valve n: AVC PGN 65072 + n, AVEF 65040 + n
    fail_safe = "block"        # or "float": what the valve does when commands stop
    dm1 = "DM1"                # the valve's DM1: an active DTC is a valve fault

Frames are then matched by PGN and source address, not by the whole 29-bit ID; the
command goes out as AVC (the signed command to port flow and extend or retract). A
``valve_lockstep`` flag may come in a message of its own there (the emulator's
``EmulatorClock``: AVEF has no room for it).

Every profile is checked when loaded: each mapped message and signal exists in the DBC,
each unit is one of the quantity's, agrees with the unit the DBC gives the signal, and
every error names the file and key (the caller's error class: the gateway's and the
emulator's ``ConfigError``; :class:`ProfileError` by default). A user's DBC
is read as cantools reads real files (not strictly): the messages the profile maps must
pass cantools' strict checks, a problem in any other message is a warning naming it, as
is a DBC unit the project cannot read (``Unit_Bar``): the profile's unit is used.
Messages may have 11-bit or 29-bit IDs, as the DBC declares them.
"""

from __future__ import annotations

import logging
import math
from dataclasses import dataclass, field, replace
from pathlib import Path
from typing import Any
import cantools

from . import (DBC_DIR, HilError, cycle_time_s, e2e, j1939, no_cycle_time, read_dbc,
               strict_problem)
from .toml_tables import read_toml

log = logging.getLogger(__name__)


class ProfileError(HilError, ValueError):
    """A profile that cannot be read or does not check (when the caller names no error
    class of its own)."""

#: The project's own profile (the emulator's DBC).
DEFAULT_PROFILE = DBC_DIR / "hydraulic_hil.profile.toml"

ANGLE = {"rad": 1.0, "mrad": 1e-3, "deg": math.pi / 180.0, "rev": 2.0 * math.pi}
ANGULAR_VELOCITY = {"rad/s": 1.0, "mrad/s": 1e-3, "deg/s": math.pi / 180.0,
                    "rpm": 2.0 * math.pi / 60.0}
PRESSURE = {"Pa": 1.0, "kPa": 1e3, "MPa": 1e6, "bar": 1e5, "mbar": 1e2,
            "psi": 6894.757293168361}
VOLTAGE = {"V": 1.0, "mV": 1e-3, "%": None}  # %: of command_full_scale_v
NUMBER = {"": 1.0}
#: The units a valve command with a ``neutral`` may be in (the signal's own: the
#: mapping is by its neutral and range, not by a unit's factor).
SETPOINT_UNITS = ("V", "mV", "%", "mA", "permille", "\u2030", "")

#: Quantity -> (its units, required). The setpoint (an angle, or a velocity demand: a
#: joystick) comes in a message of its own, for ``gateway run --reference bus``.
INPUTS: dict[str, tuple[dict, bool]] = {
    "angle": (ANGLE, True),
    "velocity": (ANGULAR_VELOCITY, False),
    "pressure_a": (PRESSURE, True),
    "pressure_b": (PRESSURE, True),
    "pressure_supply": (PRESSURE, False),
    "spool_position": (VOLTAGE, False),
    "valve_state": (NUMBER, False),
    "valve_lockstep": (NUMBER, False),
    "setpoint_angle": (ANGLE, False),
    "setpoint_velocity": (ANGULAR_VELOCITY, False),
}
#: The setpoint's quantities: a profile maps one of them, or neither.
SETPOINTS = ("setpoint_angle", "setpoint_velocity")
OUTPUTS: dict[str, tuple[dict, bool]] = {
    "valve_command": (VOLTAGE, True),
    "mode": (NUMBER, False),
    "source_counter": (NUMBER, False),
}
INTEGRITY = ("e2e", "counter", "none")
_UNIT_SETS = (ANGLE, ANGULAR_VELOCITY, PRESSURE, VOLTAGE)


@dataclass(frozen=True)
class SignalMap:
    """One quantity on one signal: ``si = sign * (scale * x + offset) * factor``."""

    quantity: str
    message: str
    signal: str
    unit: str = ""
    factor: float = 1.0  # the unit's value in SI units
    scale: float = 1.0
    offset: float = 0.0
    sign: float = 1.0
    valid: str | None = None  # velocity: a flag signal, 1 when the value is valid
    following: tuple[int, ...] = (1,)  # valve_state: the values that mean "following"
    values: tuple[int, int, int] = (0, 1, 2)  # mode: the signal's null, control, stop
    #: Outputs: the raw integers the signal may be sent with (its bits, the DBC's range
    #: and the profile's ``min``/``max``; :func:`raw_range`), None for a float signal.
    raw: tuple[int, int] | None = None
    #: Outputs: the physical values (DBC units) it may be sent with, low to high.
    span: tuple[float, float] = (-math.inf, math.inf)

    @property
    def gain(self) -> float:
        """``a`` of ``si = a * x + b``."""
        return self.sign * self.scale * self.factor

    @property
    def bias(self) -> float:
        """``b`` of ``si = a * x + b``."""
        return self.sign * self.offset * self.factor

    def to_si(self, x: float) -> float:
        return self.gain * x + self.bias

    def from_si(self, value: float) -> float:
        return (value - self.bias) / self.gain


@dataclass(frozen=True)
class MessageSpec:
    name: str
    integrity: str = "e2e"
    counter_signal: str | None = None
    cycle_ms: float | None = None  # overrides the DBC's GenMsgCycleTime


@dataclass(frozen=True)
class CanopenSpec:
    """A CANopen valve (CiA 408) the gateway starts, configures and watches."""

    node_id: int
    eds: Path  # its object dictionary
    heartbeat_ms: int = 100  # the producer heartbeat time the gateway sets (0x1017)
    heartbeat_timeout_ms: int = 350  # no heartbeat for this long: the valve is lost
    start_timeout_s: float = 5.0  # for each step of the start (SDO, NMT, heartbeat)


@dataclass(frozen=True)
class J1939Spec:
    """The gateway as a J1939 node: its NAME and preferred address, the valve it drives."""

    name: j1939.Name
    address: int  # preferred source address
    valve: int = 0  # auxiliary valve number, 0..15
    fail_safe: j1939.FailSafeMode = j1939.FailSafeMode.BLOCK
    dm1: str | None = None  # the valve's DM1 message in the DBC


@dataclass(frozen=True)
class DeviceProfile:
    """A validated profile; :func:`load_profile` builds it."""

    name: str
    dbc: Path
    inputs: dict[str, SignalMap]
    outputs: dict[str, SignalMap]
    messages: dict[str, MessageSpec]
    sync: str | None = None
    command_full_scale_v: float = 10.0
    source: str = "<profile>"
    db: cantools.database.can.Database | None = field(default=None, compare=False,
                                                      repr=False)
    canopen: CanopenSpec | None = None
    j1939: J1939Spec | None = None
    #: What the loader warned of (problems in messages the profile does not map, DBC
    #: units it cannot read), one line each, also logged.
    warnings: tuple[str, ...] = ()

    def integrity(self, message: str) -> str:
        spec = self.messages.get(message)
        return "none" if spec is None else spec.integrity


_default_data: dict | None = None


def default_profile(db: cantools.database.can.Database,
                    error: type[Exception] = ProfileError) -> DeviceProfile:
    """The project's own profile on ``db`` (the project's DBC, or a variant of it: one
    without the Setpoint message has no bus setpoint)."""
    global _default_data
    if _default_data is None:
        _default_data = read_toml(DEFAULT_PROFILE, error, "profile")
    data = _default_data
    names = {m.name for m in db.messages}
    setpoint = {n for q, spec in data["inputs"].items() if q in SETPOINTS
                for n in [spec["message"]]}
    if not setpoint <= names:
        data = {**data, "inputs": {q: v for q, v in data["inputs"].items() if q not in SETPOINTS},
                "messages": {n: v for n, v in data["messages"].items() if n not in setpoint}}
    return profile_from_dict(data, DEFAULT_PROFILE, db=db, error=error)


def load_profile(path: str | Path | None = None, dbc: str | Path | None = None,
                 error: type[Exception] = ProfileError) -> DeviceProfile:
    """Load and validate a device profile (default: the project's own); ``dbc``
    replaces the DBC the profile names.

    Raises
    ------
    error
        The file cannot be read or parsed, or any key is missing, unknown or wrong.
    """
    path = Path(path) if path else DEFAULT_PROFILE
    return profile_from_dict(read_toml(path, error, "profile"), path, dbc, error=error)


def profile_from_dict(data: dict, path: Path, dbc: str | Path | None = None,
                      db: cantools.database.can.Database | None = None,
                      error: type[Exception] = ProfileError) -> DeviceProfile:
    """Validate a parsed profile; ``dbc`` or ``db`` replace the DBC it names (read as
    a user's DBC: :func:`hydraulic_hil_dbc.read_dbc` without strict mode)."""
    src = str(path)

    def fail(where: str, why: str) -> Exception:
        return error(f"{src}: {where}: {why}")

    _only(data, {"device", "messages", "inputs", "outputs", "canopen", "j1939"}, "", fail)
    device = _table(data, "device", fail)
    _only(device, {"name", "dbc", "sync", "command_full_scale_v"}, "[device]", fail)
    if "dbc" not in device and dbc is None and db is None:
        raise fail("[device]", "missing key 'dbc'")
    dbc_path = Path(dbc) if dbc is not None else (path.parent / str(device.get("dbc", "")))
    if db is None:
        db = read_dbc(dbc_path, error, strict=False)
    warned: list[str] = []

    def warn(text: str) -> None:
        warned.append(text)
        log.warning("warning: %s", text)
    full_scale = device.get("command_full_scale_v", 10.0)
    if not (isinstance(full_scale, (int, float)) and math.isfinite(full_scale) and full_scale > 0):
        raise fail("[device] command_full_scale_v", f"must be a number > 0, got {full_scale!r}")
    names = {m.name: m for m in db.messages}
    sync = device.get("sync")
    if sync is not None and sync not in names:
        raise fail("[device] sync", f"the DBC has no message {sync!r}")

    messages = {}
    for name, spec in _table(data, "messages", fail).items():
        where = f"[messages.{name}]"
        if name not in names:
            raise fail(where, f"the DBC has no message {name!r}")
        if not isinstance(spec, dict):
            raise fail(where, "must be a table")
        _only(spec, {"integrity", "counter_signal", "cycle_ms"}, where, fail)
        integrity = spec.get("integrity", "none")
        if integrity not in INTEGRITY:
            raise fail(f"{where} integrity", f"must be one of {', '.join(INTEGRITY)}, "
                                             f"got {integrity!r}")
        msg = names[name]
        counter = spec.get("counter_signal")
        if integrity == "e2e" and msg.length != 8:
            raise fail(where, f"E2E protection needs an 8-byte frame, {name} has {msg.length}")
        if integrity == "e2e":
            for sig in (e2e.crc_signal(name), e2e.counter_signal(name)):  # byte 0, byte 1
                _signal(msg, sig, f"{where} integrity", fail)
        if integrity == "counter":
            if counter is None:
                raise fail(where, "integrity 'counter' needs counter_signal")
            sig = _signal(msg, counter, f"{where} counter_signal", fail)
            if sig.length < 4 or sig.is_signed or sig.is_float:
                raise fail(f"{where} counter_signal", "an alive counter must be an unsigned "
                                                      "integer of at least 4 bits")
        elif counter is not None:
            raise fail(f"{where} counter_signal", f"only for integrity 'counter', not {integrity!r}")
        cycle = spec.get("cycle_ms")
        if cycle is not None and not (isinstance(cycle, (int, float)) and math.isfinite(cycle)
                                      and cycle > 0):
            raise fail(f"{where} cycle_ms", f"must be a number > 0, got {cycle!r}")
        messages[name] = MessageSpec(name, integrity, counter,
                                     None if cycle is None else float(cycle))

    inputs = _maps(_table(data, "inputs", fail), INPUTS, "inputs", names, full_scale, fail,
                   warn)
    outputs = _maps(_table(data, "outputs", fail), OUTPUTS, "outputs", names, full_scale, fail,
                    warn)
    for m in (*inputs.values(), *outputs.values()):
        messages.setdefault(m.message, MessageSpec(m.message, "none"))
    co = _canopen(data.get("canopen"), path, fail)
    jn = _j1939(data.get("j1939"), db, names, fail)
    used = {*messages, *([sync] if sync else []), *([jn.dm1] if jn and jn.dm1 else [])}
    for msg in db.messages:  # cantools' strict checks: refused where used, else named
        why = strict_problem(msg)
        if why is not None and msg.name in used:
            raise fail(f"[messages.{msg.name}]" if msg.name in data.get("messages", {})
                       else "[device] dbc", f"{dbc_path}: message {msg.name}: {why}")
        if why is not None:
            warn(f"{dbc_path}: message {msg.name} (not used by the profile): {why}")
    if jn is None:
        _check_outputs(outputs, names, full_scale, fail)
    profile = DeviceProfile(str(device.get("name", path.stem)), dbc_path, inputs, outputs,
                            messages, sync, float(full_scale), src, db, co, jn,
                            tuple(warned))
    _check_layout(profile, names, fail)
    return profile


def raw_range(sig, minimum: float | None = None,
              maximum: float | None = None) -> tuple[int, int]:
    """The raw integers an integer signal can carry: what its bits hold, within the
    DBC's range and ``[minimum, maximum]`` (physical, the DBC's units; None: no bound).

    Parameters
    ----------
    sig : cantools Signal
        Its length, sign, scale, offset, minimum and maximum are read.
    minimum, maximum : float, optional
        Further bounds on the physical value ``x = scale * raw + offset``.

    Returns
    -------
    (int, int)
        The lowest and highest raw value; empty (low > high) when none fits. A bound
        within 1e-9 (relative) of a step counts as on it.
    """
    n = sig.length
    lo, hi = (-(1 << (n - 1)), (1 << (n - 1)) - 1) if sig.is_signed else (0, (1 << n) - 1)
    scale, offset = float(sig.scale), float(sig.offset)
    for bound, upper in ((sig.minimum, False), (minimum, False), (sig.maximum, True),
                         (maximum, True)):
        if bound is None:
            continue
        r = (float(bound) - offset) / scale
        if upper == (scale > 0):  # a bound on the raw value from above
            hi = min(hi, _step(r, math.floor))
        else:
            lo = max(lo, _step(r, math.ceil))
    return lo, hi


def _step(r: float, towards) -> int:
    k = round(r)
    return k if abs(r - k) <= 1e-9 * max(1.0, abs(r)) else int(towards(r))


def _span(sig, raw: tuple[int, int] | None, minimum=None, maximum=None) -> tuple[float, float]:
    """The physical values (DBC units) of ``raw``'s ends, low to high; a float signal's
    bounds (the DBC's and the profile's) where it has no raw range."""
    if raw is None:
        lows = [v for v in (sig.minimum, minimum) if v is not None]
        highs = [v for v in (sig.maximum, maximum) if v is not None]
        return (max(lows) if lows else -math.inf, min(highs) if highs else math.inf)
    ends = [r * float(sig.scale) + float(sig.offset) for r in raw]
    return min(ends), max(ends)


#: The coarsest resolution of a valve command the loader takes, as a share of the full
#: command (a 4-bit signed command, 1/7 of it a step, is refused; 8 bits, 1/127, not).
COARSEST_STEP = 0.1


def _check_outputs(outputs: dict[str, SignalMap], names: dict, full_scale: float,
                   fail) -> None:
    """Refuse what an output's signal cannot carry: the full command both ways (to one
    resolution step), a mode value or a source counter (0..15) not held exactly."""
    cmd = outputs["valve_command"]
    sig = names[cmd.message].get_signal_by_name(cmd.signal)
    lo, hi = sorted(cmd.to_si(x) for x in cmd.span)
    step = abs(cmd.gain * float(sig.scale)) * (1.0 + 1e-9) if not sig.is_float else 0.0
    if step > COARSEST_STEP * full_scale:
        raise fail("[outputs] valve_command",
                   f"{cmd.message}.{cmd.signal} moves the valve in steps of {step:.6g} V, "
                   f"coarser than {COARSEST_STEP:g} of the full command "
                   f"{_g(full_scale)} V (command_full_scale_v): no servo valve's command")
    if not (lo <= -full_scale + step and hi >= full_scale - step):
        raw = "" if cmd.raw is None else \
            f", raw {cmd.raw[0]}..{cmd.raw[1]} of {sig.length} bits"
        dbc = "" if sig.minimum is None and sig.maximum is None else \
            f", DBC range {_g(sig.minimum)}..{_g(sig.maximum)}"
        hint = "give the signal's neutral (and min, max) in [outputs] valve_command" \
            if lo >= -step or hi <= step else "narrow command_full_scale_v or widen the signal"
        raise fail("[outputs] valve_command",
                   f"{cmd.message}.{cmd.signal} carries {_g(cmd.span[0])}..{_g(cmd.span[1])}"
                   f" {cmd.unit}{dbc}{raw}: {lo:+.6g}..{hi:+.6g} V, not the full command "
                   f"-{_g(full_scale)}..+{_g(full_scale)} V (command_full_scale_v): {hint}")
    checks = [("mode", v, f"value {v}") for v in outputs["mode"].values] \
        if "mode" in outputs else []
    if "source_counter" in outputs:
        checks += [("source_counter", v, "a 4-bit sample counter (0..15)") for v in (0, 15)]
    for q, v, what in checks:
        sm = outputs[q]
        sig = names[sm.message].get_signal_by_name(sm.signal)
        r = (v - float(sig.offset)) / float(sig.scale)
        if sig.is_float or round(r) != _step(r, math.floor) or \
                not sm.raw[0] <= round(r) <= sm.raw[1]:
            raise fail(f"[outputs] {q}", f"{sm.message}.{sm.signal} cannot carry {what}: it "
                                         f"holds {_g(sm.span[0])}..{_g(sm.span[1])} in steps of "
                                         f"{_g(float(sig.scale))}")


def _g(v) -> str:
    return "none" if v is None else f"{v:.6g}"


def _canopen(spec: Any, path: Path, fail) -> CanopenSpec | None:
    if spec is None:
        return None
    if not isinstance(spec, dict):
        raise fail("[canopen]", "must be a table")
    _only(spec, {"node_id", "eds", "heartbeat_ms", "heartbeat_timeout_ms", "start_timeout_s"},
          "[canopen]", fail)
    for key in ("node_id", "eds"):
        if key not in spec:
            raise fail("[canopen]", f"missing key {key!r}")
    node_id = spec["node_id"]
    if isinstance(node_id, bool) or not isinstance(node_id, int) or not 1 <= node_id <= 127:
        raise fail("[canopen] node_id", f"must be 1..127, got {node_id!r}")
    eds = path.parent / str(spec["eds"])
    if not eds.is_file():
        raise fail("[canopen] eds", f"no such file {eds}")
    out = CanopenSpec(node_id, eds)
    for key, kind in (("heartbeat_ms", int), ("heartbeat_timeout_ms", int),
                      ("start_timeout_s", (int, float))):
        v = spec.get(key, getattr(out, key))
        if isinstance(v, bool) or not isinstance(v, kind) or not (0 < v < 65536):
            raise fail(f"[canopen] {key}", f"must be a number > 0, got {v!r}")
        out = replace(out, **{key: v})
    if out.heartbeat_timeout_ms <= out.heartbeat_ms:
        raise fail("[canopen] heartbeat_timeout_ms", "must be longer than heartbeat_ms")
    return out


#: The NAME fields a ``[j1939]`` table may set, with their defaults.
_NAME_DEFAULTS = {"identity_number": 0x0CAFE, "manufacturer_code": 0x7FF, "ecu_instance": 0,
                  "function_instance": 0, "function": 0x81, "vehicle_system": 0,
                  "vehicle_system_instance": 0, "industry_group": 5,
                  "arbitrary_address_capable": True}


def _j1939(spec: Any, db, names: dict, fail) -> J1939Spec | None:
    """The ``[j1939]`` table: required on a J1939 DBC, refused on any other."""
    protocol = db.dbc.attributes.get("ProtocolType") if db.dbc else None
    is_j1939 = protocol is not None and protocol.value == "J1939"
    if spec is None:
        if is_j1939:
            raise fail("[j1939]", "missing: the DBC is a J1939 one (ProtocolType J1939)")
        return None
    if not is_j1939:
        raise fail("[j1939]", "the DBC is not a J1939 one (no ProtocolType J1939)")
    if not isinstance(spec, dict):
        raise fail("[j1939]", "must be a table")
    _only(spec, {"address", "valve", "fail_safe", "dm1", *_NAME_DEFAULTS}, "[j1939]", fail)
    gateway = next((n for n in db.nodes if n.name == "GATEWAY"), None)
    default = None if gateway is None or gateway.dbc is None else \
        gateway.dbc.attributes.get("NmStationAddress")
    address = spec.get("address", None if default is None else default.value)
    if isinstance(address, bool) or not isinstance(address, int) or not 0 <= address <= 253:
        raise fail("[j1939] address", f"must be a claimable address 0..253, got {address!r}")
    fields = {}
    for key, default_value in _NAME_DEFAULTS.items():
        v = spec.get(key, default_value)
        flag = isinstance(default_value, bool)
        if flag != isinstance(v, bool) or not isinstance(v, int):
            raise fail(f"[j1939] {key}",
                       f"must be {'true or false' if flag else 'an integer'}, got {v!r}")
        fields[key] = v
    try:
        name = j1939.Name(**fields)
    except ValueError as exc:
        raise fail("[j1939]", str(exc)) from None
    valve = spec.get("valve", 0)
    if isinstance(valve, bool) or not isinstance(valve, int) or not 0 <= valve <= 15:
        raise fail("[j1939] valve", f"must be an auxiliary valve number 0..15, got {valve!r}")
    fail_safe = spec.get("fail_safe", "block")
    modes = {"block": j1939.FailSafeMode.BLOCK, "float": j1939.FailSafeMode.FLOAT}
    if fail_safe not in modes:
        raise fail("[j1939] fail_safe", f"must be 'block' or 'float', got {fail_safe!r}")
    dm1 = spec.get("dm1")
    if dm1 is not None and (dm1 not in names or
                            j1939.message_key(names[dm1].frame_id)[0] != j1939.PGN_DM1):
        raise fail("[j1939] dm1", f"the DBC has no DM1 message {dm1!r} (PGN 65226)")
    return J1939Spec(name, address, valve, modes[fail_safe], dm1)


def _check_layout(p: DeviceProfile, names: dict, fail) -> None:
    enc, prs = p.inputs["angle"].message, p.inputs["pressure_a"].message
    for q in ("pressure_b", "pressure_supply"):
        if q in p.inputs and p.inputs[q].message != prs:
            raise fail(f"[inputs] {q}", f"must be in the message of pressure_a ({prs}): the "
                                        "gateway reads a sample's pressures from one frame")
    if "velocity" in p.inputs and p.inputs["velocity"].message != enc:
        raise fail("[inputs] velocity", f"must be in the message of angle ({enc})")
    if enc == prs:
        raise fail("[inputs] pressure_a", "angle and pressures must come in two messages")
    status = [p.inputs[q].message for q in ("spool_position", "valve_state", "valve_lockstep")
              if q in p.inputs and (q != "valve_lockstep" or p.j1939 is None)]
    if len(set(status)) > 1:
        raise fail("[inputs]", "spool_position, valve_state and valve_lockstep must be in "
                               "one message (the valve's status)")
    if status and "spool_position" not in p.inputs:
        raise fail("[inputs]", "a valve status needs spool_position")
    if status and status[0] in (enc, prs):
        raise fail("[inputs] spool_position", "the valve's status must be a message of its own")
    cmd = p.outputs["valve_command"].message
    for q in ("mode", "source_counter"):
        if q in p.outputs and p.outputs[q].message != cmd:
            raise fail(f"[outputs] {q}", f"must be in the message of valve_command ({cmd})")
    if cmd in (enc, prs, *status):
        raise fail("[outputs] valve_command", "the command must be a message of its own")
    setpoint = [q for q in SETPOINTS if q in p.inputs]
    if len(setpoint) > 1:
        raise fail("[inputs]", "map setpoint_angle or setpoint_velocity, not both")
    if setpoint:
        name = p.inputs[setpoint[0]].message
        if name in (enc, prs, cmd, *status):
            raise fail(f"[inputs] {setpoint[0]}", "the setpoint must be a message of its own")
        if p.messages[name].cycle_ms is None and not cycle_time_s(names[name]):
            raise fail(f"[messages.{name}]", f"{name} {no_cycle_time(names[name])}, or set "
                                             "cycle_ms (a setpoint's timeout is cycles of it)")
    for name in (enc, prs):
        if p.integrity(name) == "none" and p.sync is None:
            raise fail(f"[messages.{name}]", "a sample message without counter or CRC needs "
                                             "[device] sync (a SYNC message that numbers samples)")
    for name in (enc, prs, *status):
        spec = p.messages[name]
        if spec.cycle_ms is None and not cycle_time_s(names[name]):
            raise fail(f"[messages.{name}]", f"{name} {no_cycle_time(names[name])}, or set "
                                             "cycle_ms")


def _maps(table: dict, allowed: dict, section: str, names: dict, full_scale: float,
          fail, warn) -> dict[str, SignalMap]:
    out = {}
    for q, (_, required) in allowed.items():
        if required and q not in table:
            raise fail(f"[{section}]", f"missing key {q!r}")
    for q, spec in table.items():
        where = f"[{section}] {q}"
        if q not in allowed:
            raise fail(where, f"unknown quantity (known: {', '.join(allowed)})")
        if not isinstance(spec, dict):
            raise fail(where, "must be a table {message = ..., signal = ...}")
        extra = {"velocity": {"valid"}, "valve_state": {"following"},
                 "mode": {"values"}, "valve_command": {"neutral", "min", "max"}}.get(q, set())
        _only(spec, {"message", "signal", "unit", "scale", "offset", "sign", *extra}, where, fail)
        for key in ("message", "signal"):
            if not isinstance(spec.get(key), str):
                raise fail(where, f"missing key {key!r}")
        msg = names.get(spec["message"])
        if msg is None:
            raise fail(f"{where} message", f"the DBC has no message {spec['message']!r}")
        sig = _signal(msg, spec["signal"], f"{where} signal", fail)
        units = allowed[q][0]
        by_neutral = q == "valve_command" and "neutral" in spec
        if by_neutral:
            units = dict.fromkeys(SETPOINT_UNITS, 1.0)
        unit = spec.get("unit", "" if units is NUMBER or by_neutral else None)
        if unit not in units:
            raise fail(f"{where} unit", f"{unit!r} is not a unit of {q} (one of "
                                        f"{', '.join(repr(u) for u in units)})")
        dbc_unit = (sig.unit or "").strip()
        if dbc_unit and units is not NUMBER and dbc_unit != unit:
            known = [other for other in (*_UNIT_SETS, units) if dbc_unit in other]
            if known:
                raise fail(f"{where} unit", f"the DBC gives {spec['message']}.{sig.name} "
                                            f"in {dbc_unit!r}, the profile says {unit!r}")
            warn(f"{where}: the DBC gives {spec['message']}.{sig.name} in {dbc_unit!r}, a unit "
                 f"the project cannot read: taken as the profile's {unit!r}")
        factor = units[unit] if units[unit] is not None else full_scale / 100.0
        if by_neutral and ("scale" in spec or "offset" in spec):
            raise fail(where, "neutral maps the command by itself: give scale and offset "
                              "or neutral, not both")
        nums = {}
        for key, default in (("scale", 1.0), ("offset", 0.0), ("sign", 1)):
            v = spec.get(key, default)
            if isinstance(v, bool) or not isinstance(v, (int, float)) or not math.isfinite(v):
                raise fail(f"{where} {key}", f"must be a finite number, got {v!r}")
            nums[key] = float(v)
        if nums["sign"] not in (1.0, -1.0):
            raise fail(f"{where} sign", f"must be 1 or -1, got {spec['sign']!r}")
        if nums["scale"] == 0.0:
            raise fail(f"{where} scale", "must not be 0")
        valid = spec.get("valid")
        if valid is not None:
            _signal(msg, valid, f"{where} valid", fail)
        following = spec.get("following", 1)
        following = following if isinstance(following, list) else [following]
        if not following or any(isinstance(v, bool) or not isinstance(v, int)
                                for v in following):
            raise fail(f"{where} following", f"must be an integer or a list of integers, "
                                             f"got {spec['following']!r}")
        values = spec.get("values", [0, 1, 2])
        if not (isinstance(values, list) and len(values) == 3 and
                all(isinstance(v, int) and not isinstance(v, bool) for v in values)):
            raise fail(f"{where} values", f"must be 3 integers (null, control, stop), got "
                                          f"{values!r}")
        bounds = {}
        for key in ("min", "max", "neutral"):
            v = spec.get(key)
            if v is not None and (isinstance(v, bool) or not isinstance(v, (int, float))
                                  or not math.isfinite(v)):
                raise fail(f"{where} {key}", f"must be a finite number, got {v!r}")
            bounds[key] = None if v is None else float(v)
        if (bounds["min"] is not None or bounds["max"] is not None) and not by_neutral:
            raise fail(where, "min and max are the range of a command with a neutral: give "
                              "neutral too")
        raw = None if sig.is_float or section != "outputs" else \
            raw_range(sig, bounds["min"], bounds["max"])
        if raw is not None:
            held = _span(sig, raw_range(sig))
            for key, beyond in (("min", lambda v: v < held[0]), ("max", lambda v: v > held[1])):
                if bounds[key] is not None and beyond(bounds[key]) and \
                        abs(bounds[key] - held[key == "max"]) > abs(float(sig.scale)) * 1e-6:
                    raise fail(f"{where} {key}", f"{_g(bounds[key])} is beyond what "
                                                 f"{msg.name}.{sig.name} holds "
                                                 f"({_g(held[0])}..{_g(held[1])})")
        if raw is not None and raw[0] > raw[1]:
            raise fail(where, f"{msg.name}.{sig.name} holds no value in "
                              f"{_g(bounds['min'])}..{_g(bounds['max'])} (its bits and the "
                              f"DBC's range {_g(sig.minimum)}..{_g(sig.maximum)})")
        span = _span(sig, raw, bounds["min"], bounds["max"])
        if by_neutral:
            neutral = bounds["neutral"]
            half = min(span[1] - neutral, neutral - span[0])
            if not half > 0:
                raise fail(f"{where} neutral", f"{_g(neutral)} must lie inside the range "
                                               f"{_g(span[0])}..{_g(span[1])} {unit}")
            # si = sign * (scale * x + offset) volts: x = neutral is 0 V, half is full scale
            nums["scale"], nums["offset"], factor = full_scale / half, \
                -neutral * full_scale / half, 1.0
        out[q] = SignalMap(q, msg.name, sig.name, unit, factor, nums["scale"], nums["offset"],
                           nums["sign"], valid, tuple(following), tuple(values), raw, span)
    return out


def _signal(msg, name: str, where: str, fail):
    for sig in msg.signals:
        if sig.name == name:
            return sig
    raise fail(where, f"message {msg.name} has no signal {name!r}")


def _table(data: dict, key: str, fail) -> dict:
    v = data.get(key, {})
    if not isinstance(v, dict):
        raise fail(f"[{key}]", "must be a table")
    return v


def _only(table: dict, allowed: set, where: str, fail) -> None:
    for key in table:
        if key not in allowed:
            raise fail(where or f"[{key}]", f"unknown key {key!r}")
