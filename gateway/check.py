"""Pre-flight check of a CAN bus before the gateway sends anything: ``gateway check``.

Listens for a while, then judges what it heard against the DBC: which of its messages
are on the bus, their cycle times and jitter against the DBC's ``GenMsgCycleTime``,
their length, alive counters and E2E CRCs, frames the DBC does not define, and the bus
load (each frame's bits counted exactly, stuff bits included:
:mod:`hydraulic_hil_dbc.wire`); whether the DBC's periodic messages fit the bitrate at
their cycle times (worst case), which fails the check when they do not; and, for
SocketCAN, what the kernel says of the interface (``ip -details -json link``: up or
down, bitrate, CAN controller state, error counters).

**J1939.** On a DBC whose messages are J1939 (cantools' ``Message.protocol ==
"j1939"``, from the DBC's ``ProtocolType`` ``J1939``) a 29-bit frame is matched to its
message by PGN and source address (:func:`hydraulic_hil_dbc.j1939.message_key`), not
by the whole ID: a sender may use another priority, and a PDU1 message has one ID per
destination. The per-message checks are then those of an 11-bit message. The check
also lists the address claims heard (Address Claimed, PGN 60928: each source address
with the NAMEs that claimed it; two NAMEs on one address are flagged, and the lower
NAME keeps it, J1939-81), the Cannot Claims (from 254), the source addresses that sent
the DBC's messages without a claim heard, and the frames of no DBC message by PGN and
source (:class:`J1939Check`). None of these fails the check: claims come at power-up,
which a listen after it does not hear; a node that lost its address falls silent, and
its messages then fail as missing.

:func:`check_frames` is pure (frames in, verdicts out); :func:`link_info` asks iproute2;
:func:`listen` reads the bus.
"""

from __future__ import annotations

import json
import subprocess
import time
from dataclasses import asdict, dataclass, field
from pathlib import Path
from typing import Callable

import can
import cantools
import numpy as np

from hydraulic_hil_dbc import cycle_time_s, e2e, j1939
from hydraulic_hil_dbc.e2e import COUNTER_MASK, COUNTER_MODULO
from hydraulic_hil_dbc.wire import PlannedLoad, PlannedMessage, message_bits, planned_load

from .codec import decode_columns
# A needed message's largest gap is at most TIMEOUT_CYCLES cycles: the gateway's
# staleness timeout, past which it would go to its safe state.
from .config import CYCLE_TOLERANCE, JITTER_LIMIT, TIMEOUT_CYCLES
#: The DBC node that is the gateway (every DBC of the project names it so): on a J1939
#: DBC without a device profile, what it reads is what the check needs
#: (:func:`j1939_inputs`).
GATEWAY_NODE = "GATEWAY"


@dataclass(frozen=True)
class LinkInfo:
    """A network interface as the kernel reports it (``ip -details -json link``)."""

    name: str
    up: bool
    kind: str | None  # "can", "vcan", ...
    bitrate_bps: int | None
    controller_state: str | None  # "ERROR-ACTIVE", "ERROR-PASSIVE", "BUS-OFF", ...
    tx_errors: int | None
    rx_errors: int | None

    @property
    def healthy(self) -> bool:
        return self.up and self.controller_state in (None, "ERROR-ACTIVE")


@dataclass(frozen=True)
class MessageCheck:
    """One DBC message as heard on the bus. Times in ms."""

    name: str
    frame_id: int
    needed: bool  # the gateway cannot run without it
    dbc_cycle_ms: float | None
    frames: int = 0
    cycle_ms: float | None = None  # mean time between frames
    jitter_ms: float | None = None  # p99 of |period - DBC cycle|
    max_gap_ms: float | None = None  # the longest time between two frames
    wrong_length: int = 0
    counter_errors: int = 0  # alive counter not +1 (mod 16) from the frame before
    crc_errors: int = 0
    problems: tuple[str, ...] = ()
    pgn: int | None = None  # J1939: the PGN and source address it is matched by
    source_address: int | None = None

    @property
    def ok(self) -> bool:
        return not self.problems

    def as_dict(self) -> dict:
        """The fields, ``ok`` and the IDs in hex; ``pgn`` and ``source_address`` only for
        a J1939 message."""
        d = {**asdict(self), "ok": self.ok, "frame_id": f"0x{self.frame_id:03X}"}
        if self.pgn is None:
            del d["pgn"], d["source_address"]
        else:
            d["pgn"], d["source_address"] = f"0x{self.pgn:05X}", f"0x{self.source_address:02X}"
        return d


def _name_dict(name: j1939.Name) -> dict:
    """A NAME for JSON: ``name`` (64 bits in hex) and its fields."""
    return {"name": f"0x{name.value:016X}", **asdict(name)}


@dataclass(frozen=True)
class AddressClaim:
    """The Address Claimed frames (PGN 60928) heard from one source address."""

    address: int
    names: tuple[j1939.Name, ...]  # the distinct NAMEs that claimed it, first heard first
    frames: int

    @property
    def contested(self) -> bool:
        """Two NAMEs or more claimed the address."""
        return len(self.names) > 1

    @property
    def holder(self) -> j1939.Name:
        """The NAME that keeps the address: the numerically lowest (J1939-81)."""
        return min(self.names)

    def as_dict(self) -> dict:
        return {"frames": self.frames, "names": [_name_dict(n) for n in self.names],
                "contested": self.contested, "holder": f"0x{self.holder.value:016X}"}


@dataclass(frozen=True)
class J1939Check:
    """What a J1939 bus says besides its DBC messages (none of it fails the check)."""

    claims: tuple[AddressClaim, ...] = ()  # by address
    cannot_claim: tuple[j1939.Name, ...] = ()  # Address Claimed from 254, distinct NAMEs
    #: Source addresses that sent DBC messages and claimed no address during the listen.
    unclaimed_sources: tuple[int, ...] = ()
    #: Frames of no DBC message: PGN -> source address -> count (an Address Claimed that
    #: is not 8 bytes counts here too).
    unknown_pgns: dict[int, dict[int, int]] = field(default_factory=dict)

    def as_dict(self) -> dict:
        """``address_claims`` (source address -> :meth:`AddressClaim.as_dict`),
        ``cannot_claim``, ``unclaimed_sources`` and ``unknown_pgns`` (PGN -> source ->
        count), addresses and PGNs in hex."""
        return {"address_claims": {f"0x{c.address:02X}": c.as_dict() for c in self.claims},
                "cannot_claim": [_name_dict(n) for n in self.cannot_claim],
                "unclaimed_sources": [f"0x{a:02X}" for a in self.unclaimed_sources],
                "unknown_pgns": {f"0x{p:05X}": {f"0x{a:02X}": n for a, n in sorted(by.items())}
                                 for p, by in sorted(self.unknown_pgns.items())}}


@dataclass(frozen=True)
class CheckResult:
    duration_s: float
    frames: int
    link: LinkInfo | None
    bus_load_percent: float | None
    bits_per_s: float
    messages: tuple[MessageCheck, ...]
    unknown_ids: dict[int, int] = field(default_factory=dict)  # frame ID -> count
    cycle_tolerance: float = CYCLE_TOLERANCE  # the fraction a mean cycle may be off
    jitter_limit: float = JITTER_LIMIT  # p99 jitter at most this fraction of the cycle
    timeout_cycles: float = TIMEOUT_CYCLES  # the largest gap at most this many cycles
    #: What the DBC's periodic messages need of the bitrate (None: no bitrate known).
    planned: PlannedLoad | None = None
    #: Address claims and sources, for a J1939 DBC (None for an 11-bit one).
    j1939: J1939Check | None = None

    @property
    def ok(self) -> bool:
        """Everything the gateway needs is present and healthy."""
        return (self.link is None or self.link.healthy) and \
            (self.planned is None or self.planned.fits) and \
            all(m.ok for m in self.messages if m.needed)

    def as_dict(self) -> dict:
        return {"ok": self.ok, "duration_s": self.duration_s, "frames": self.frames,
                "cycle_tolerance": self.cycle_tolerance, "jitter_limit": self.jitter_limit,
                "timeout_cycles": self.timeout_cycles,
                "link": None if self.link is None else asdict(self.link),
                "bus_load_percent": self.bus_load_percent, "bits_per_s": self.bits_per_s,
                "planned_load": None if self.planned is None else self.planned.as_dict(),
                "messages": [m.as_dict() for m in self.messages],
                "unknown_ids": {f"0x{k:X}": v for k, v in sorted(self.unknown_ids.items())},
                **({} if self.j1939 is None else self.j1939.as_dict())}


def link_info(channel: str) -> LinkInfo | None:
    """What ``ip -details -json link show dev CHANNEL`` says, or None if there is no
    such interface. Without iproute2, what sysfs says (up or down only)."""
    try:
        run = subprocess.run(["ip", "-details", "-json", "link", "show", "dev", channel],
                             capture_output=True, text=True, timeout=10)
    except FileNotFoundError:
        try:
            flags = int(Path(f"/sys/class/net/{channel}/flags").read_text(), 16)
        except (OSError, ValueError):
            return None
        return LinkInfo(channel, bool(flags & 0x1), None, None, None, None, None)
    if run.returncode != 0:
        return None
    dev = json.loads(run.stdout)[0]
    info = dev.get("linkinfo", {})
    data = info.get("info_data", {})
    berr = data.get("berr_counter", {})
    return LinkInfo(name=dev.get("ifname", channel), up="UP" in dev.get("flags", ()),
                    kind=info.get("info_kind"),
                    bitrate_bps=data.get("bittiming", {}).get("bitrate"),
                    controller_state=data.get("state"), tx_errors=berr.get("tx"),
                    rx_errors=berr.get("rx"))


def listen(bus: can.BusABC, duration_s: float,
           clock: Callable[[], float] = time.monotonic) -> list[can.Message]:
    """Every frame received on ``bus`` for ``duration_s`` seconds (sends nothing)."""
    frames = []
    end = clock() + duration_s
    while (left := end - clock()) > 0:
        msg = bus.recv(timeout=left)
        if msg is not None:
            frames.append(msg)
    return frames


def check_frames(frames: list[can.Message], db: cantools.database.can.Database,
                 needed: set[str], duration_s: float, link: LinkInfo | None = None,
                 cycle_tolerance: float = CYCLE_TOLERANCE,
                 integrity: dict[str, tuple[str, str | None]] | None = None,
                 cycles_ms: dict[str, float] | None = None,
                 jitter_limit: float = JITTER_LIMIT,
                 timeout_cycles: float = TIMEOUT_CYCLES,
                 bitrate_bps: int | None = None) -> CheckResult:
    """Judge ``frames`` (received over ``duration_s`` s, time-stamped) against ``db``.

    A needed message fails when it is missing, its mean cycle is off the DBC's by more
    than ``cycle_tolerance`` (a fraction of the DBC's cycle), the p99 of its frames'
    ``|period - cycle|`` exceeds ``jitter_limit`` cycles, the longest time between two
    of its frames exceeds ``timeout_cycles`` cycles (a 4-bit counter cannot see 16
    frames lost, the clock can), or any of its frames has
    the wrong length, a counter that does not advance by one, or a bad E2E CRC (the last
    two as ``integrity`` says: message name -> (``"e2e"``, ``"counter"`` or ``"none"``,
    the counter signal), a device profile's; a message it does not name is checked as
    its signals' names say, :func:`integrity_by_name`).
    ``cycles_ms`` (message name -> ms) overrides the DBC's cycle times.

    On a J1939 DBC the frames are matched by PGN and source address, and the result's
    :attr:`~CheckResult.j1939` has the address claims and the unknown PGNs (see the
    module's docstring); elsewhere a frame is its DBC message's when its ID and frame
    format (11-bit or 29-bit) are the message's.

    The bitrate is the interface's (``link``) or else ``bitrate_bps`` (what the user
    says the bus runs at; a virtual bus has none). With one, the bus load heard is given,
    and the check fails when the DBC's periodic messages at their cycle times need more
    than the bitrate in the worst case (:func:`planned_messages`): such a loop cannot
    keep its cycle on that bus, whatever this short listen heard.

    Raises
    ------
    ValueError
        Two J1939 messages of ``db`` have one PGN and source address.
    """
    by_key = j1939_index(db)
    heard: dict[str, list[can.Message]] = {}
    unknown: dict[int, int] = {}
    unknown_pgns: dict[int, dict[int, int]] = {}
    claims: list[tuple[int, j1939.Name]] = []
    bits = 0
    known = {(m.frame_id, bool(m.is_extended_frame)): m.name for m in db.messages}
    for msg in frames:
        if msg.is_error_frame:
            continue
        bits += message_bits(msg)
        if by_key and msg.is_extended_id and not msg.is_remote_frame:
            pgn, source = key = j1939.message_key(msg.arbitration_id)
            claimed = pgn == j1939.PGN_ADDRESS_CLAIMED and msg.dlc == 8
            if claimed:  # a claim, whether or not the DBC has the message
                claims.append((source, j1939.Name.from_bytes(bytes(msg.data))))
            if key in by_key:
                heard.setdefault(by_key[key].name, []).append(msg)
            elif not claimed:
                by_source = unknown_pgns.setdefault(pgn, {})
                by_source[source] = by_source.get(source, 0) + 1
            continue
        name = None if msg.is_remote_frame else \
            known.get((msg.arbitration_id, bool(msg.is_extended_id)))
        if name is None:  # (each ID in the frame format its message is declared with)
            unknown[msg.arbitration_id] = unknown.get(msg.arbitration_id, 0) + 1
            continue
        heard.setdefault(name, []).append(msg)
    integrity, cycles_ms = integrity or {}, cycles_ms or {}
    limits = (cycle_tolerance, jitter_limit, timeout_cycles)
    checks = [_check_message(m, heard.get(m.name, []), m.name in needed, limits,
                             integrity.get(m.name), cycles_ms.get(m.name))
              for m in sorted(db.messages, key=lambda m: m.frame_id)]
    bits_per_s = bits / duration_s if duration_s > 0 else 0.0
    load = planned = None
    bitrate = link.bitrate_bps if link is not None and link.bitrate_bps else bitrate_bps
    if bitrate:
        load = 100.0 * bits_per_s / bitrate
        planned = planned_load(planned_messages(db, cycles_ms), bitrate)
    bus = _j1939_check(claims, checks, unknown_pgns) if by_key else None
    return CheckResult(duration_s, len(frames), link, load, bits_per_s, tuple(checks),
                       unknown, cycle_tolerance, jitter_limit, timeout_cycles, planned, bus)


def is_j1939(db: cantools.database.can.Database) -> bool:
    """Whether ``db`` has J1939 messages (cantools: a DBC with ``ProtocolType``
    ``J1939``)."""
    return any(m.protocol == "j1939" for m in db.messages)


def j1939_index(db: cantools.database.can.Database
                ) -> dict[tuple[int, int], cantools.database.can.Message]:
    """The J1939 messages of ``db`` by ``(PGN, source address)``, what a frame is matched
    by; empty for an 11-bit DBC.

    Raises
    ------
    ValueError
        Two messages have one PGN and source address (a frame could be either).
    """
    out: dict[tuple[int, int], cantools.database.can.Message] = {}
    for m in db.messages:
        if m.protocol != "j1939":
            continue
        key = j1939.message_key(m.frame_id)
        if key in out:
            raise ValueError(f"J1939 messages {out[key].name} and {m.name} both have PGN "
                             f"0x{key[0]:05X} from source 0x{key[1]:02X}")
        out[key] = m
    return out


def j1939_inputs(db: cantools.database.can.Database) -> set[str]:
    """What the gateway needs of a J1939 DBC when no device profile says: the periodic
    J1939 messages (with a cycle time) another node sends to :data:`GATEWAY_NODE` (a
    signal of theirs received by it), DM1 excepted (diagnostics, sent once a second: the
    loop runs without it). For ``dbc/j1939_machine.dbc``: AVEF0, BoomAngle,
    BoomPressures."""
    return {m.name for m in j1939_index(db).values()
            if GATEWAY_NODE not in m.senders and GATEWAY_NODE in m.receivers
            and cycle_time_s(m) and j1939.message_key(m.frame_id)[0] != j1939.PGN_DM1}


def _j1939_check(claims: list[tuple[int, j1939.Name]], checks: list[MessageCheck],
                 unknown_pgns: dict[int, dict[int, int]]) -> J1939Check:
    """The claims heard (source address, NAME; in order) and the messages' checks as a
    :class:`J1939Check`."""
    names: dict[int, list[j1939.Name]] = {}
    frames: dict[int, int] = {}
    for address, name in claims:
        seen = names.setdefault(address, [])
        if name not in seen:
            seen.append(name)
        frames[address] = frames.get(address, 0) + 1
    cannot = tuple(names.pop(j1939.NULL_ADDRESS, ()))
    frames.pop(j1939.NULL_ADDRESS, None)
    sending = {m.source_address for m in checks if m.pgn is not None and m.frames}
    return J1939Check(tuple(AddressClaim(a, tuple(names[a]), frames[a]) for a in sorted(names)),
                      cannot, tuple(sorted(sending - set(names))), unknown_pgns)


def planned_messages(db: cantools.database.can.Database,
                     cycles_ms: dict[str, float] | None = None) -> list[PlannedMessage]:
    """The DBC's messages that have a cycle time (``cycles_ms``, message name -> ms,
    overrides the DBC's), as the loop puts them on the bus."""
    cycles_ms = cycles_ms or {}
    out = []
    for m in sorted(db.messages, key=lambda m: m.frame_id):
        cycle_s = 1e-3 * cycles_ms[m.name] if m.name in cycles_ms else cycle_time_s(m)
        if cycle_s:
            out.append(PlannedMessage(m.name, m.frame_id, m.is_extended_frame, m.length,
                                      cycle_s))
    return out


def integrity_by_name(message: cantools.database.can.Message) -> tuple[str, str | None]:
    """The integrity check a message's signal names give it, where no profile says:
    ``("e2e", None)``, the project's E2E protection, with ``<Message>_CRC`` and
    ``<Message>_Counter``; on a J1939 message (no E2E profile there) ``("counter",
    "<Message>_Counter")`` with the counter alone, checked modulo its width; else
    ``("none", None)``."""
    if e2e.is_protected(message):
        return "e2e", None
    counter = e2e.counter_signal(message.name)
    if message.protocol == "j1939" and counter in {s.name for s in message.signals}:
        return "counter", counter
    return "none", None


def _check_message(message: cantools.database.can.Message, msgs: list[can.Message],
                   needed: bool, limits: tuple[float, float, float],
                   integrity: tuple[str, str | None] | None,
                   cycle_ms: float | None) -> MessageCheck:
    cycle_s = cycle_time_s(message)
    dbc_ms = cycle_ms or (1e3 * cycle_s if cycle_s else None)
    pgn, source = (j1939.message_key(message.frame_id) if message.protocol == "j1939"
                   else (None, None))
    if not msgs:
        return MessageCheck(message.name, message.frame_id, needed, dbc_ms,
                            problems=("missing",) if needed else (), pgn=pgn,
                            source_address=source)
    if integrity is None:
        integrity = integrity_by_name(message)
    kind, counter = integrity
    wrong = [m for m in msgs if m.dlc != message.length]
    good = [bytes(m.data) for m in msgs if m.dlc == message.length]
    counter_errors = crc_errors = 0
    if kind != "none" and len(good) > 1:
        if kind == "e2e":
            c, modulus = np.array([d[1] & COUNTER_MASK for d in good]), COUNTER_MODULO
        else:
            rows = np.array([d.ljust(8, b"\0") for d in good], dtype="S8").view(np.uint8)
            c = decode_columns(message, rows.reshape(-1, 8), (counter,))[counter]
            modulus = 1 << message.get_signal_by_name(counter).length
        counter_errors = int(np.count_nonzero((np.diff(c.astype(np.int64)) % modulus) != 1))
    if kind == "e2e":
        data_id = e2e.message_data_id(message)
        crc_errors = sum(e2e.crc(data_id, d) != d[0] for d in good)
    cycle = jitter = gap = None
    problems = []
    cycle_tolerance, jitter_limit, timeout_cycles = limits
    if len(msgs) > 1:
        t = np.array([m.timestamp for m in msgs])
        periods = np.diff(t) * 1e3
        cycle = float((t[-1] - t[0]) * 1e3 / (len(t) - 1))  # mean: jitter does not move it
        gap = float(periods.max())
        if dbc_ms:
            jitter = float(np.percentile(np.abs(periods - dbc_ms), 99))
            if abs(cycle - dbc_ms) > cycle_tolerance * dbc_ms:
                problems.append(f"cycle {cycle:.3g} ms, DBC {dbc_ms:g} ms")
            if jitter > jitter_limit * dbc_ms:
                problems.append(f"jitter p99 {jitter:.3g} ms > {jitter_limit * dbc_ms:.3g} ms")
            if gap > timeout_cycles * dbc_ms:
                problems.append(f"gap {gap:.3g} ms > timeout {timeout_cycles * dbc_ms:.3g} ms")
    elif dbc_ms:
        problems.append("too few frames to time")
    if wrong:
        problems.append(f"{len(wrong)} frames with the wrong length")
    if counter_errors:
        problems.append(f"{counter_errors} counter errors")
    if crc_errors:
        problems.append(f"{crc_errors} CRC errors")
    return MessageCheck(message.name, message.frame_id, needed, dbc_ms, len(msgs), cycle,
                        jitter, gap, len(wrong), counter_errors, crc_errors,
                        tuple(problems) if needed else (), pgn, source)


def table(result: CheckResult) -> str:
    """The check as a table for the terminal."""
    lines = []
    link = result.link
    if link is not None:
        rate = f"{link.bitrate_bps} bit/s" if link.bitrate_bps else "no bitrate (virtual)"
        errs = "" if link.tx_errors is None else f", errors tx {link.tx_errors} rx {link.rx_errors}"
        lines.append(f"interface {link.name} ({link.kind or '?'}): {'up' if link.up else 'DOWN'}, "
                     f"{rate}, state {link.controller_state or '-'}{errs}")
    load = "n/a" if result.bus_load_percent is None else f"{result.bus_load_percent:.1f} %"
    lines.append(f"{result.frames} frames in {result.duration_s:g} s, "
                 f"{result.bits_per_s / 1e3:.1f} kbit/s, bus load {load}")
    plan = result.planned
    if plan is not None:
        lines.append(f"planned: the DBC's {len(plan.messages)} periodic messages need "
                     f"{plan.bits_per_s / 1e3:.1f} kbit/s in the worst case, "
                     f"{100 * plan.load:.0f} % of {plan.bitrate_bps / 1e3:g} kbit/s"
                     + ("" if plan.fits else ": the loop does not fit this bus (a slower "
                        "DBC, fewer frames, or a faster bus)"))
    bus = result.j1939
    ids = f"{'pgn':>7s} {'sa':>4s}" if bus is not None else f"{'id':>6s}"
    lines.append(f"{'message':18s} {ids} {'need':>4s} {'frames':>7s} {'cycle ms':>9s} "
                 f"{'DBC ms':>7s} {'jitter':>7s} {'gap ms':>8s} {'cnt':>4s} {'crc':>4s}  verdict")
    def f(v: float | None) -> str:
        return "-" if v is None else f"{v:.3f}"

    for m in result.messages:
        verdict = "ok" if m.ok and m.frames else ("; ".join(m.problems) or "absent")
        if bus is None:
            ids = f"0x{m.frame_id:03X}"
        elif m.pgn is None:
            ids = f"{f'0x{m.frame_id:X}':>12s}"
        else:
            ids = f"0x{m.pgn:05X} 0x{m.source_address:02X}"
        lines.append(f"{m.name:18s} {ids} {'yes' if m.needed else '':>4s} "
                     f"{m.frames:7d} {f(m.cycle_ms):>9s} {f(m.dbc_cycle_ms):>7s} "
                     f"{f(m.jitter_ms):>7s} {f(m.max_gap_ms):>8s} {m.counter_errors:4d} "
                     f"{m.crc_errors:4d}  {verdict}")
    if result.unknown_ids:
        lines.append("unknown frames: " + ", ".join(
            f"0x{k:X} x{v}" for k, v in sorted(result.unknown_ids.items())))
    if bus is not None:
        lines.extend(_j1939_lines(bus))
    lines.append("PASS: the gateway may be armed" if result.ok else
                 "FAIL: do not arm the gateway")
    return "\n".join(lines)


def _j1939_lines(bus: J1939Check) -> list[str]:
    """The table's lines on a J1939 bus's address claims and sources."""
    def name(n: j1939.Name) -> str:
        return (f"NAME 0x{n.value:016X} (function {n.function}, manufacturer "
                f"{n.manufacturer_code}, identity {n.identity_number})")

    lines = [f"address claims (PGN {j1939.PGN_ADDRESS_CLAIMED}):"
             + ("" if bus.claims else " none heard")]
    for c in bus.claims:
        lines.append(f"  0x{c.address:02X} {name(c.holder)} x{c.frames}" + (
            "" if not c.contested else
            f": CONTESTED by {len(c.names)} NAMEs ("
            + ", ".join(f"0x{n.value:016X}" for n in c.names)
            + "), the lower keeps it (J1939-81)"))
    if bus.cannot_claim:
        lines.append("cannot claim (from 254): " + "; ".join(map(name, bus.cannot_claim)))
    if bus.unclaimed_sources:
        lines.append("warning: no address claim heard from "
                     + ", ".join(f"0x{a:02X}" for a in bus.unclaimed_sources)
                     + ", a sender of the DBC's messages (nodes claim at power-up: "
                       "listen while the machine starts to hear them)")
    if bus.unknown_pgns:
        lines.append("unknown PGNs: " + ", ".join(
            f"0x{p:05X} from 0x{a:02X} x{n}" for p, by in sorted(bus.unknown_pgns.items())
            for a, n in sorted(by.items())))
    return lines
