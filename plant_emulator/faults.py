"""Fault injection: what the emulator does wrong on purpose, scheduled in sample time.

A :class:`Scenario` is a list of :class:`Fault` records, from a TOML file
(``plant-emulator run --faults scenario.toml``) or from ``--fault`` one-liners. Each fault
is active over ``[start_s, end_s)`` of the plant's sample time, so a lockstep run hits
exactly the same frames every time. :class:`FaultInjector` is pure: the emulator asks it,
once per period, what to do to the sensor reading, to the frames about to be sent, to
the valve and to the supply; it never touches a bus or a clock.

Two kinds are not faults of the rig but events of the machine: ``payload`` (the boom
picks up or sets down a load) and ``load_torque`` (an external torque steps). They
change the plant's parameters, not its frames: :class:`ParameterSchedule` says which
overrides are in force at a sample time, and
:class:`~plant_emulator.sensors.SensedPlant` applies them, so ``gateway simulate`` and
the bus emulator follow the same rule. When such an entry ends, the parameter goes back
to the plant file's value.

Kinds, and what ``target`` names for each:

======================  =============  ==================================================
kind                    target         effect
======================  =============  ==================================================
drop                    message        frame not sent (``rate`` per frame, at most ``count``
                                       frames of each message)
silence                 message        every frame of the target not sent
delay                   message        frame sent ``value`` periods late (an integer >= 1)
duplicate               message        frame sent twice
reorder                 message        frames of samples k and k+1 swapped
corrupt                 message        one data bit flipped, CRC left as it was
bad_crc                 message        CRC byte wrong
freeze_counter          message        alive counter stops (CRC recomputed: valid frames)
skip_counter            message        alive counter jumps one extra step per frame
unknown_frame           --             one extra frame at ``frame_id`` per period
stuck                   signal         sensor value frozen at its value when it starts
offset                  signal         ``value`` added (rad, rad/s or Pa)
drift                   signal         ``value`` per second added from its start (rad/s,
                                       rad/s^2 or Pa/s): a transmitter drifting
noise                   signal         white noise of rms ``value`` added
out_of_range            signal         sensor reports ``value``
stuck_spool             --             spool held at ``value`` V whatever the command
ignore_commands         --             valve commands received but not applied
supply_drop             --             supply pressure falls to ``value`` Pa
address_claim           node           J1939: one Address Claimed from the DBC node's
                                       address with NAME 0 (beats any), at its start
payload                 --             tip mass ``[boom] tip_mass_kg`` is ``value`` kg
                                       (>= 0): inertia I and gravity torque G0 change
load_torque             --             external torque d1 ``[disturbance] torque_nm`` is
                                       ``value`` N m (positive lifts the boom)
======================  =============  ==================================================

Messages: ``Encoder``, ``Pressures``, ``ValveStatus``, ``PlantTruth``, ``sensors`` (Encoder
and Pressures together) or ``all`` (the whole node). Signals: ``angle``, ``velocity``,
``pressure_a``, ``pressure_b``, ``supply``. On a J1939 DBC (``dbc/j1939_machine.dbc``)
the messages are its BoomAngle (``Encoder``), BoomPressures (``Pressures``) and AVEF0
(``ValveStatus``); there is no PlantTruth, and no CRC (``bad_crc`` changes byte 1).

``address_claim`` names a node of a J1939 DBC (``BU_`` with an ``NmStationAddress``),
e.g. ``address_claim:GATEWAY@2`` (the gateway's address taken mid-run), checked against
the DBC when the emulator starts (:func:`check_address_claims`). Aimed at one of the
emulator's own devices (``VALVE``, ``ANGLE_SENSOR``, ``PRESSURE_SENSOR``) it takes that
device's address: the device sends Cannot Claim and goes silent.

For example, a 1.58 kg load picked up at 2 s and set down at 6 s, and a 10 N m push
from 4 s on::

    [[fault]]
    kind = "payload"
    start_s = 2.0
    end_s = 6.0
    value = 1.58

    [[fault]]
    kind = "load_torque"
    start_s = 4.0
    value = 10.0

or on the command line ``--fault payload@2-6,value=1.58 --fault load_torque@4,value=10``.
Where two entries of one parameter overlap, the later one in the file wins.
"""

from __future__ import annotations

import math
from collections import Counter
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any, Callable, Iterable

import numpy as np

from hydraulic_hil_dbc import toml_tables
from hydraulic_hil_dbc.e2e import COUNTER_MASK

from .params import ConfigError

FRAME_KINDS = ("drop", "silence", "delay", "duplicate", "reorder", "corrupt", "bad_crc",
               "freeze_counter", "skip_counter")
SENSOR_KINDS = ("stuck", "offset", "drift", "noise", "out_of_range")
OTHER_KINDS = ("unknown_frame", "stuck_spool", "ignore_commands", "supply_drop",
               "address_claim")
#: Scheduled plant parameter changes: kind -> the dotted plant parameter it sets.
PARAMETER_KINDS = {"payload": "boom.tip_mass_kg", "load_torque": "disturbance.torque_nm"}
KINDS = FRAME_KINDS + SENSOR_KINDS + OTHER_KINDS + tuple(PARAMETER_KINDS)
MESSAGES = ("Encoder", "Pressures", "ValveStatus", "PlantTruth")
TARGET_GROUPS = {"sensors": ("Encoder", "Pressures"), "all": MESSAGES}
SIGNALS = ("angle", "velocity", "pressure_a", "pressure_b", "supply")
_NEEDS_VALUE = ("delay", "offset", "drift", "noise", "out_of_range", "stuck_spool", "supply_drop",
                *PARAMETER_KINDS)
#: Slack on the start and end of a fault's window (s), for sample times that are sums.
TIME_SLACK_S = 1e-12


@dataclass(frozen=True)
class Fault:
    """One scheduled fault; times in seconds of plant sample time."""

    kind: str
    target: str = ""
    start_s: float = 0.0
    end_s: float = math.inf
    rate: float = 1.0  # probability per frame or per period
    count: int | None = None  # at most this many frames (of each message) or periods
    value: float = 0.0
    frame_id: int = 0x7F0

    @property
    def label(self) -> str:
        return f"{self.kind}:{self.target}" if self.target else self.kind

    def messages(self) -> tuple[str, ...]:
        return TARGET_GROUPS.get(self.target, (self.target,))

    def active_at(self, t_s: float) -> bool:
        """Whether the fault is in force at sample time ``t_s`` (s): ``[start_s, end_s)``."""
        return self.start_s <= t_s + TIME_SLACK_S < self.end_s


def _check(f: Fault, where: str) -> Fault:
    if f.kind not in KINDS:
        raise ConfigError(f"{where}: unknown fault kind {f.kind!r} (choose from {', '.join(KINDS)})")
    if f.kind in FRAME_KINDS and f.target not in MESSAGES + tuple(TARGET_GROUPS):
        raise ConfigError(f"{where}: fault {f.kind} needs target = one of "
                          f"{', '.join(MESSAGES + tuple(TARGET_GROUPS))}, got {f.target!r}")
    if f.kind in SENSOR_KINDS and f.target not in SIGNALS:
        raise ConfigError(f"{where}: fault {f.kind} needs target = one of {', '.join(SIGNALS)}, "
                          f"got {f.target!r}")
    if not (math.isfinite(f.start_s) and f.start_s >= 0.0):
        raise ConfigError(f"{where}: start_s must be >= 0, got {f.start_s}")
    if not f.end_s > f.start_s:
        raise ConfigError(f"{where}: end_s must be after start_s, got {f.end_s}")
    if not 0.0 < f.rate <= 1.0:
        raise ConfigError(f"{where}: rate must be in (0, 1], got {f.rate}")
    if f.count is not None and f.count < 1:
        raise ConfigError(f"{where}: count must be >= 1, got {f.count}")
    if not math.isfinite(f.value):
        raise ConfigError(f"{where}: value must be finite, got {f.value}")
    if f.kind == "delay" and (f.value < 1 or f.value != int(f.value)):
        raise ConfigError(f"{where}: delay needs value = a whole number of periods >= 1")
    if f.kind == "noise" and f.value <= 0:
        raise ConfigError(f"{where}: noise needs value = rms > 0")
    if f.kind == "supply_drop" and f.value <= 0:
        raise ConfigError(f"{where}: supply_drop needs value = the supply pressure in Pa (> 0)")
    if f.kind == "address_claim" and not f.target:
        raise ConfigError(f"{where}: address_claim needs target = a node of the J1939 DBC "
                          "(its BU_ with an NmStationAddress, e.g. GATEWAY)")
    if f.kind in PARAMETER_KINDS and f.target:
        raise ConfigError(f"{where}: {f.kind} takes no target, got {f.target!r}")
    if f.kind == "payload" and f.value < 0:
        raise ConfigError(f"{where}: payload needs value = the tip mass in kg (>= 0), "
                          f"got {f.value}")
    if f.kind == "unknown_frame" and not 0 <= f.frame_id <= 0x7FF:
        raise ConfigError(f"{where}: frame_id must be an 11-bit CAN ID, got {f.frame_id}")
    return f


_KEYS = {"kind": str, "target": str, "start_s": float, "end_s": float, "rate": float,
         "count": int, "value": float, "frame_id": int}


def _from_table(table: dict[str, Any], where: str) -> Fault:
    kw: dict[str, Any] = {}
    for key, value in table.items():
        want = _KEYS.get(key)
        if want is None:
            raise ConfigError(f"{where}: unknown key {key!r} (known: {', '.join(_KEYS)})")
        ok = isinstance(value, str) if want is str else (
            isinstance(value, (int, float)) and not isinstance(value, bool)
            and (want is float or isinstance(value, int)))
        if not ok:
            raise ConfigError(f"{where}.{key}: expected {want.__name__}, got {value!r}")
        kw[key] = float(value) if want is float else value
    if "kind" not in kw:
        raise ConfigError(f"{where}: missing key 'kind'")
    if kw["kind"] in _NEEDS_VALUE and "value" not in kw:
        raise ConfigError(f"{where}: fault {kw['kind']} needs a value")
    if kw["kind"] == "unknown_frame" and "frame_id" not in kw:
        raise ConfigError(f"{where}: fault unknown_frame needs frame_id = the 11-bit CAN ID "
                          f"of the extra frame (one no message of the DBC has, e.g. 0x7F0)")
    if "frame_id" in kw and kw["kind"] != "unknown_frame":
        raise ConfigError(f"{where}.frame_id: only for an unknown_frame fault, not "
                          f"{kw['kind']!r}")
    return _check(Fault(**kw), where)


@dataclass(frozen=True)
class Scenario:
    faults: tuple[Fault, ...] = ()
    seed: int = 0


def check_address_claims(scenario: Scenario, addresses: dict[str, int]) -> None:
    """Check the ``address_claim`` faults' targets against the DBC's nodes.

    Parameters
    ----------
    scenario : Scenario
        The faults; only the ``address_claim`` ones count.
    addresses : dict
        The J1939 DBC's node name -> address (``NmStationAddress``); empty for a DBC
        that is not J1939.

    Raises
    ------
    ConfigError
        A target that is no such node (naming the choices), or the DBC not J1939.
    """
    for i, f in enumerate(scenario.faults):
        if f.kind != "address_claim":
            continue
        where = f"fault[{i}] {f.label}"
        if not addresses:
            raise ConfigError(f"{where}: address_claim needs a J1939 DBC "
                              '(BA_ "ProtocolType" "J1939", as dbc/j1939_machine.dbc)')
        if f.target not in addresses:
            raise ConfigError(f"{where}: target {f.target!r} is no node of the DBC with an "
                              f"address (choose from {', '.join(addresses)})")


def load_scenario(path: str | Path) -> Scenario:
    """Read a scenario: an optional ``seed`` and ``[[fault]]`` tables.

    Raises
    ------
    ConfigError
        Naming the file, the fault's index and the key at fault.
    """
    doc = toml_tables.read_toml(path, ConfigError, "fault scenario")
    unknown = set(doc) - {"seed", "fault"}
    if unknown:
        raise ConfigError(f"{path}: unknown key {sorted(unknown)[0]!r} (known: seed, fault)")
    seed = doc.get("seed", 0)
    if not isinstance(seed, int) or isinstance(seed, bool):
        raise ConfigError(f"{path}: seed must be an integer")
    tables = doc.get("fault", [])
    if not isinstance(tables, list):
        raise ConfigError(f"{path}: faults are [[fault]] tables")
    return Scenario(tuple(_from_table(t, f"{path}: fault[{i}]") for i, t in enumerate(tables)),
                    seed)


def parse_fault(text: str) -> Fault:
    """A one-off from the command line: ``KIND[:TARGET][@START[-END]][,key=value...]``.

    Example: ``drop:sensors@2-4,rate=0.2``, ``supply_drop@5-8,value=3.5e6`` or
    ``payload@1,value=1.58``.
    """
    where = f"--fault {text!r}"
    head, *options = text.split(",")
    spec, _, when = head.partition("@")
    kind, _, target = spec.partition(":")
    table: dict[str, Any] = {"kind": kind.strip()}
    if target:
        table["target"] = target.strip()
    if when:
        start, _, end = when.partition("-")
        try:
            table["start_s"] = float(start)
            if end:
                table["end_s"] = float(end)
        except ValueError:
            raise ConfigError(f"{where}: times must be numbers of seconds, got {when!r}") from None
    for opt in options:
        key, eq, value = opt.partition("=")
        key = key.strip()
        if not eq or key not in _KEYS or key in ("kind", "target", "start_s", "end_s"):
            raise ConfigError(f"{where}: expected key=value with key one of rate, count, "
                              f"value, frame_id; got {opt!r}")
        try:
            table[key] = int(value, 0) if _KEYS[key] is int else float(value)
        except ValueError:
            raise ConfigError(f"{where}: {key} must be a number, got {value!r}") from None
    return _from_table(table, where)


def parameter_overrides(faults: Iterable[Fault], t_s: float) -> dict[str, float]:
    """The plant parameter overrides in force at sample time ``t_s`` (s).

    Parameters
    ----------
    faults : iterable of Fault
        Any faults; only the ``payload`` and ``load_torque`` ones count.
    t_s : float
        Sample time of the plant (s).

    Returns
    -------
    dict
        Dotted plant parameter (``"boom.tip_mass_kg"`` in kg, ``"disturbance.torque_nm"``
        in N m) -> its value; a parameter with no entry in force is absent (the plant
        file's value holds). Of overlapping entries the later one wins.
    """
    out: dict[str, float] = {}
    for f in faults:
        key = PARAMETER_KINDS.get(f.kind)
        if key is not None and f.active_at(t_s):
            out[key] = f.value
    return out


@dataclass(frozen=True)
class ParameterSchedule:
    """The scheduled plant parameter changes of a scenario (``payload``, ``load_torque``)."""

    faults: tuple[Fault, ...] = ()

    def __post_init__(self) -> None:
        for i, f in enumerate(self.faults):
            if f.kind not in PARAMETER_KINDS:
                raise ConfigError(f"parameter schedule[{i}]: takes "
                                  f"{' and '.join(PARAMETER_KINDS)} only, got {f.kind!r}")
            _check(f, f"parameter schedule[{i}]")

    @classmethod
    def from_scenario(cls, scenario: Scenario) -> "ParameterSchedule":
        """The scenario's ``payload`` and ``load_torque`` entries; the rest is left out."""
        return cls(tuple(f for f in scenario.faults if f.kind in PARAMETER_KINDS))

    def __bool__(self) -> bool:
        return bool(self.faults)

    def overrides_at(self, t_s: float) -> dict[str, float]:
        """See :func:`parameter_overrides`."""
        return parameter_overrides(self.faults, t_s)


@dataclass(frozen=True)
class FaultEvent:
    """A fault starting or ending, at a sample (index and time)."""

    fault: str
    what: str  # "start" or "end"
    sample: int
    t_s: float


@dataclass
class _Active:
    fault: Fault
    used: Counter = field(default_factory=Counter)  # frames hit so far, per message
    held_value: float | None = None  # for "stuck"


@dataclass
class FaultInjector:
    """Apply a :class:`Scenario`, one period at a time.

    ``protect(frame_id, data, counter)`` re-signs a frame (alive counter and CRC) for the
    faults that change a counter but must still pass the CRC; it comes from the codec.
    """

    scenario: Scenario
    frame_ids: dict[str, int]
    protect: Callable[[int, bytes, int], bytes]
    injected: Counter = field(default_factory=Counter)
    #: ``counter_of(frame_id, data)``: a frame's alive counter; by default the E2E
    #: nibble, the low 4 bits of byte 1 (a J1939 codec has its own).
    counter_of: Callable[[int, bytes], int] | None = None

    def __post_init__(self) -> None:
        self._rng = np.random.default_rng(self.scenario.seed)
        self._names = {fid: name for name, fid in self.frame_ids.items()}
        for i, f in enumerate(self.scenario.faults):
            if f.kind == "unknown_frame" and f.frame_id in self._names:
                raise ConfigError(f"fault[{i}] {f.label}: frame_id 0x{f.frame_id:03X} is "
                                  f"{self._names[f.frame_id]}'s, not an unknown frame (choose "
                                  f"an ID no message of the DBC has)")
        self._state = [_Active(f) for f in self.scenario.faults]
        self._on: list[_Active] = []
        self._delayed: list[tuple[int, int, bytes]] = []  # (due sample, frame id, data)
        self._held: list[tuple[int, bytes]] = []  # reorder: frames of the previous sample
        self._counter_offset: Counter = Counter()  # per frame id, skip_counter
        self._frozen: dict[int, int] = {}  # per frame id, freeze_counter
        self._k = 0
        self._t_s = 0.0
        self._started: list[Fault] = []  # the faults that started this period
        #: Alive counter each message got this period (after counter faults, before any
        #: frame was dropped, delayed or reordered): what a current answer echoes.
        self.counters: dict[int, int] = {}

    # -- schedule ------------------------------------------------------------------
    def begin_period(self, k: int, t_s: float) -> list[FaultEvent]:
        """Switch faults on and off for sample ``k`` at ``t_s``; return what changed."""
        self._k = k
        self._t_s = t_s
        changed = []
        on = []
        self._started = []
        for a in self._state:
            active = a.fault.active_at(t_s)
            was = a in self._on
            if active and not was:
                changed.append(FaultEvent(a.fault.label, "start", k, t_s))
                self._started.append(a.fault)
            elif was and not active:
                changed.append(FaultEvent(a.fault.label, "end", k, t_s))
                a.held_value = None
                if a.fault.kind == "freeze_counter":
                    for name in a.fault.messages():
                        self._frozen.pop(self.frame_ids.get(name, -1), None)
            if active:
                on.append(a)
        self._on = on
        return changed

    def _hits(self, a: _Active, name: str) -> bool:
        f = a.fault
        if f.count is not None and a.used[name] >= f.count:
            return False
        if f.rate < 1.0 and self._rng.random() >= f.rate:
            return False
        a.used[name] += 1
        self.injected[f"{f.kind}:{name}"] += 1
        return True

    def _active(self, *kinds: str) -> list[_Active]:
        return [a for a in self._on if a.fault.kind in kinds]

    def in_force(self) -> tuple[Fault, ...]:
        """The faults in force this period (switched on by the last :meth:`begin_period`)."""
        return tuple(a.fault for a in self._on)

    def started(self, kind: str) -> list[Fault]:
        """The faults of ``kind`` that started in this period (at its
        :meth:`begin_period`), each counted as injected once."""
        out = [f for f in self._started if f.kind == kind]
        for f in out:
            self.injected[f.label] += 1
        return out

    # -- what the sensors say ------------------------------------------------------
    def sensor(self, name: str, value: float) -> float:
        """The reported value of signal ``name`` given its true reading."""
        for a in self._on:
            f = a.fault
            if f.target != name or f.kind not in SENSOR_KINDS:
                continue
            if f.kind == "stuck":
                if a.held_value is None:
                    a.held_value = value
                    self.injected[f"stuck:{name}"] += 1
                value = a.held_value
            elif f.kind == "offset":
                value = value + f.value
            elif f.kind == "drift":
                value = value + f.value * (self._t_s - f.start_s)
            elif f.kind == "noise":
                value = value + float(self._rng.normal(0.0, f.value))
            elif f.kind == "out_of_range":
                value = f.value
        return value

    # -- the valve and the supply ---------------------------------------------------
    def commands_ignored(self) -> bool:
        return bool(self._active("ignore_commands"))

    def stuck_spool_v(self) -> float | None:
        stuck = self._active("stuck_spool")
        return stuck[-1].fault.value if stuck else None

    def supply_pressure_pa(self, nominal_pa: float) -> float:
        drop = self._active("supply_drop")
        return drop[-1].fault.value if drop else nominal_pa

    # -- the plant's parameters ------------------------------------------------------
    def parameter_overrides(self, t_s: float) -> dict[str, float]:
        """The plant parameter overrides in force at ``t_s`` (s); see
        :func:`parameter_overrides`. The plant applies them itself
        (:class:`~plant_emulator.sensors.SensedPlant`); this is the same rule, for asking."""
        return parameter_overrides(self.scenario.faults, t_s)

    # -- frames ------------------------------------------------------------------------
    def frames(self, frames: list[tuple[int, bytes]]) -> list[tuple[int, bytes]]:
        """The frames to put on the bus this period, given the ones the emulator built."""
        out: list[tuple[int, bytes]] = []
        held_now: list[tuple[int, bytes]] = []
        for fid, data in frames:
            name = self._names.get(fid, "")
            data = self._counters(fid, name, data)
            acts = [a for a in self._on if a.fault.kind in FRAME_KINDS
                    and name in a.fault.messages()]
            if any(a.fault.kind == "silence" and self._hits(a, name) for a in acts):
                continue
            if any(a.fault.kind == "drop" and self._hits(a, name) for a in acts):
                continue
            for a in acts:
                if a.fault.kind == "corrupt" and self._hits(a, name):
                    bit = int(self._rng.integers(12, 64))  # any bit past the CRC and counter
                    b = bytearray(data)
                    b[bit // 8] ^= 1 << (bit % 8)
                    data = bytes(b)
                elif a.fault.kind == "bad_crc" and self._hits(a, name):
                    data = bytes((data[0] ^ 0x5A,)) + data[1:]
            delay = [a for a in acts if a.fault.kind == "delay"]
            if delay and self._hits(delay[0], name):
                self._delayed.append((self._k + int(delay[0].fault.value), fid, data))
                continue
            reorder = [a for a in acts if a.fault.kind == "reorder"]
            swapped = any(f == fid for f, _ in self._held)  # k+1 goes out before k
            if reorder and not swapped and self._hits(reorder[0], name):
                held_now.append((fid, data))
                continue
            out.append((fid, data))
            if any(a.fault.kind == "duplicate" and self._hits(a, name) for a in acts):
                out.append((fid, data))
        out.extend(self._held)  # last period's held frames go after this period's
        self._held = held_now
        due = [d for d in self._delayed if d[0] <= self._k]
        self._delayed = [d for d in self._delayed if d[0] > self._k]
        out.extend((fid, data) for _, fid, data in due)
        for a in self._active("unknown_frame"):
            if self._hits(a, f"0x{a.fault.frame_id:03X}"):
                out.append((a.fault.frame_id, bytes(8)))
        return out

    def _counter(self, fid: int, data: bytes) -> int:
        return data[1] & COUNTER_MASK if self.counter_of is None else self.counter_of(fid, data)

    def _counters(self, fid: int, name: str, data: bytes) -> bytes:
        data = self._recount(fid, name, data)
        self.counters[fid] = self._counter(fid, data)
        return data

    def _recount(self, fid: int, name: str, data: bytes) -> bytes:
        counter = self._counter(fid, data)
        for a in self._on:
            if name not in a.fault.messages():
                continue
            if a.fault.kind == "skip_counter" and self._hits(a, name):
                self._counter_offset[fid] += 1
            elif a.fault.kind == "freeze_counter":
                if fid not in self._frozen:
                    self._frozen[fid] = (counter + self._counter_offset[fid]) & COUNTER_MASK
                self.injected[f"freeze_counter:{name}"] += 1
        if fid in self._frozen:
            return self.protect(fid, data, self._frozen[fid])
        if self._counter_offset[fid]:
            return self.protect(fid, data, counter + self._counter_offset[fid])
        return data

