"""SAE J1939 / ISO 11783 for the valves and sensors of a mobile machine: 29-bit IDs, the
NAME and address claim (J1939-81), the auxiliary valve messages (ISO 11783-7) and DM1
(J1939-73).

Pure: bytes, IDs and times (s) in, bytes, records and frames to send out. Nothing here
touches a bus or reads a clock; the nodes send what :class:`AddressClaimer` returns.

**IDs** (J1939-21). A 29-bit ID is ``priority (3) | EDP (1) | DP (1) | PF (8) | PS (8) |
SA (8)``. With PF < 240 (PDU1) PS is the destination address and the PGN's low byte is
0; with PF >= 240 (PDU2) PS is the group extension, part of the PGN, and the frame goes
to everyone. Packing and unpacking are cantools' (:mod:`cantools.j1939`); what this
module adds, and where it differs from those helpers:

- cantools works in PF and PS bytes and has no destination address: here a PDU1 PGN and
  a destination make the ID, and an ID gives a destination (255, global, for PDU2).
- cantools' ``reserved`` field is J1939's extended data page (EDP) bit; both count it in
  the 18-bit PGN.
- cantools finds a DBC message by its exact 29-bit ID
  (``Database.get_message_by_frame_id``), priority and destination included. A J1939
  receiver matches by PGN and source address (:func:`message_key`): a sender may change
  the priority, and a PDU1 message has one ID per destination.
- cantools raises ``cantools.j1939.Error``; this module raises :class:`ValueError`.

**Sources** for the message layouts (ISO 11783-7 and J1939-73 are not public; the
layouts below are those of the public SPN and PGN database of the ISOBUS standard):

- Auxiliary Valve Command, PGN 65072 + n: isobus.net PGN 65072-65087 (AV00C..AV15C) and
  SPN 1907 (port flow, 0.4 %/bit, byte 1), 7872 (resolution mode, byte 2 bits 1-2: 00
  standard only, 01 extended and standard valid), 1908 (valve state, byte 3 bits 1-4: 0
  block, 1 extend, 2 retract, 3 float, 15 don't care), 1909 (fail-safe mode, byte 3 bits
  7-8: 00 block, 01 float, 11 don't care), 7856 (extended-resolution port flow, bytes
  4-5, 0.0015625 %/bit, 0..100 %); priority 3, 8 bytes. The issue's layout agrees.
- Auxiliary Valve Estimated Flow, PGN 65040 + n: isobus.net SPN 1985 and 14307's pages
  (extend and retract port estimated flow, 1 %/bit, offset -125 %, -125..125 %; 100 %
  maximum flow out of the port, -100 % maximum flow back through it), SPN 1915 (valve
  state: 0 blocked, 1 extend, 2 retract, 3 floating, 14 error, 15 not available) and the
  estimated flow limit status (3 bits: 0 not limited, 1 operator limited, 2 limited
  high, 3 limited low, 6 non-recoverable fault, 7 not available). Their places in the
  8 bytes (flows in bytes 1 and 2, state in byte 3 bits 1-4, fail-safe mode in byte 3
  bits 7-8, limit status in byte 4 bits 6-8) follow Open-SAE-J1939
  (``Auxiliary_Valve_Estimated_Flow.c``), the one public implementation whose scaling
  agrees with the SPN database. The newer high-resolution estimated flow (SPN 9736 and
  on, 16 bits, 0.004 %/bit) is not decoded; bytes 5-8 are sent as all ones, "not
  available", which the SPN defines as "only the original resolution is populated".
- DM1, PGN 65226: J1939-73 as the public J1939 literature gives it (lamp status byte 1,
  flash byte 2, then 4-byte DTCs: SPN 19 bits, FMI 5, conversion method, occurrence
  count 7), with conversion method version 4 (CM = 0: the SPN's bits in ascending
  order, least significant byte first).

Bits are numbered as J1939 does: byte 1 is the first byte, bit 1 its least significant.
"""

from __future__ import annotations

import math
from dataclasses import dataclass, field
from enum import Enum, IntEnum
from functools import total_ordering
from typing import NamedTuple, TypeVar

from cantools import j1939 as _cj

# --- Addresses and PGNs ----------------------------------------------------------------

#: The destination "everyone" (PDU1) and the address of a PDU2 frame.
GLOBAL_ADDRESS = 255
#: The source address of a node without one (Cannot Claim Address).
NULL_ADDRESS = 254
#: Address Claimed (J1939-81), PDU1 to global; 8 bytes, the NAME.
PGN_ADDRESS_CLAIMED = 0xEE00
#: Request (J1939-21), PDU1; 3 bytes, the requested PGN, least significant byte first.
PGN_REQUEST = 0xEA00
#: Acknowledgement (J1939-21), PDU1, sent to the global address; 8 bytes: the control
#: byte (:class:`AckControl`), the group function, two reserved, the address
#: acknowledged, the PGN.
PGN_ACKNOWLEDGEMENT = 0xE800
#: Auxiliary Valve Command of valve 0; valve n is ``PGN_AVC + n`` (n = 0..15).
PGN_AVC = 0xFE30
#: Auxiliary Valve Estimated Flow of valve 0; valve n is ``PGN_AVEF + n``.
PGN_AVEF = 0xFE10
#: DM1, active diagnostic trouble codes (J1939-73).
PGN_DM1 = 0xFECA
#: The PGNs of proprietary B, PDU2 with a manufacturer's group extension.
PROPRIETARY_B = range(0xFF00, 0x10000)

#: Default priorities: control messages 3, the rest 6 (J1939-21, ISO 11783-7).
PRIORITY_CONTROL = 3
PRIORITY_DEFAULT = 6

#: J1939-81: a node waits this long after its Address Claimed before it uses the address
#: (s).
CLAIM_WAIT_S = 0.25


class J1939Id(NamedTuple):
    """A decoded 29-bit ID. ``destination_address`` is 255 (global) for PDU2."""

    priority: int
    pgn: int
    source_address: int
    destination_address: int


class Frame(NamedTuple):
    """A frame to send: 29-bit ``frame_id`` and its ``data``."""

    frame_id: int
    data: bytes


def is_pdu1(pgn: int) -> bool:
    """Whether ``pgn`` is PDU1 (PF < 240: addressed to one destination)."""
    return _cj.is_pdu_format_1((pgn >> 8) & 0xFF)


def frame_id(pgn: int, source_address: int, destination_address: int = GLOBAL_ADDRESS,
             priority: int = PRIORITY_DEFAULT) -> int:
    """The 29-bit ID of a message.

    Parameters
    ----------
    pgn : int
        Parameter group number (18 bits); a PDU1 PGN has 0 in its low byte.
    source_address, destination_address : int
        0..255. The destination goes into PS for PDU1; a PDU2 PGN takes only 255.
    priority : int
        0 (highest) .. 7.

    Raises
    ------
    ValueError
        Out of range, a PDU1 PGN with a PS byte, a PDU2 PGN with a destination.
    """
    try:
        edp, dp, pf, ps = _cj.pgn_unpack(pgn)
        if _cj.is_pdu_format_1(pf):
            if ps != 0:
                raise ValueError(f"PDU1 PGN 0x{pgn:05X} has a PS byte (the destination "
                                 f"goes there): use 0x{pgn & 0x3FF00:05X}")
            ps = destination_address
        elif destination_address != GLOBAL_ADDRESS:
            raise ValueError(f"PDU2 PGN 0x{pgn:05X} is sent to everyone, not to "
                             f"{destination_address}")
        if not 0 <= source_address <= 255 or not 0 <= ps <= 255:
            raise ValueError(f"addresses are 0..255, got {source_address}, {ps}")
        return _cj.frame_id_pack(priority, edp, dp, pf, ps, source_address)
    except _cj.Error as exc:
        raise ValueError(str(exc)) from None


def parse_id(frame_id_: int) -> J1939Id:
    """Priority, PGN, source and destination of a 29-bit ID (destination 255 for PDU2).

    Raises
    ------
    ValueError
        ``frame_id_`` is not 0..0x1FFFFFFF.
    """
    try:
        f = _cj.frame_id_unpack(frame_id_)
        pgn = _cj.pgn_from_frame_id(frame_id_)
    except _cj.Error as exc:
        raise ValueError(str(exc)) from None
    dest = f.pdu_specific if _cj.is_pdu_format_1(f.pdu_format) else GLOBAL_ADDRESS
    return J1939Id(f.priority, pgn, f.source_address, dest)


def message_key(frame_id_: int) -> tuple[int, int]:
    """``(PGN, source address)``: what a J1939 receiver matches a frame by."""
    i = parse_id(frame_id_)
    return i.pgn, i.source_address


# --- NAME (J1939-81) -------------------------------------------------------------------

#: The NAME's fields from its least significant bit, with their widths in bits.
_NAME_FIELDS = (("identity_number", 21), ("manufacturer_code", 11), ("ecu_instance", 3),
                ("function_instance", 5), ("function", 8), ("reserved", 1),
                ("vehicle_system", 7), ("vehicle_system_instance", 4),
                ("industry_group", 3), ("arbitrary_address_capable", 1))


@total_ordering
@dataclass(frozen=True)
class Name:
    """The 64-bit NAME of a J1939 node (J1939-81), field by field.

    Ordered by :attr:`value`: a numerically lower NAME has the higher priority and keeps a
    contested address. :meth:`to_bytes` gives the 8 data bytes of Address Claimed, least
    significant byte first.
    """

    identity_number: int = 0
    manufacturer_code: int = 0
    ecu_instance: int = 0
    function_instance: int = 0
    function: int = 0
    reserved: int = 0
    vehicle_system: int = 0
    vehicle_system_instance: int = 0
    industry_group: int = 0
    arbitrary_address_capable: bool = False

    def __post_init__(self) -> None:
        for name, width in _NAME_FIELDS:
            v = int(getattr(self, name))
            if not 0 <= v < 1 << width:
                raise ValueError(f"NAME field {name} is {width} bits, got {v}")

    @property
    def value(self) -> int:
        """The NAME as one 64-bit integer."""
        v, shift = 0, 0
        for name, width in _NAME_FIELDS:
            v |= int(getattr(self, name)) << shift
            shift += width
        return v

    @classmethod
    def from_value(cls, value: int) -> "Name":
        if not 0 <= value < 1 << 64:
            raise ValueError(f"a NAME is 64 bits, got 0x{value:X}")
        kw: dict[str, int | bool] = {}
        for name, width in _NAME_FIELDS:
            kw[name] = value & ((1 << width) - 1)
            value >>= width
        kw["arbitrary_address_capable"] = bool(kw["arbitrary_address_capable"])
        return cls(**kw)  # type: ignore[arg-type]

    def to_bytes(self) -> bytes:
        """The 8 data bytes of Address Claimed (little-endian)."""
        return self.value.to_bytes(8, "little")

    @classmethod
    def from_bytes(cls, data: bytes) -> "Name":
        if len(data) != 8:
            raise ValueError(f"a NAME is 8 bytes, got {len(data)}")
        return cls.from_value(int.from_bytes(data, "little"))

    def __lt__(self, other: "Name") -> bool:
        return self.value < other.value


# --- Address claim (J1939-81) ----------------------------------------------------------

class ClaimState(Enum):
    IDLE = "idle"            # not started
    CLAIMED = "claimed"      # holds ``address`` (usable CLAIM_WAIT_S after the claim)
    CANNOT_CLAIM = "cannot claim"  # no address: sent Cannot Claim from 254


@dataclass(frozen=True)
class ClaimEvent:
    """One change of a claimer's address, for the log and the report.

    ``kind``: ``claimed`` (sent a claim for ``address``), ``defended`` (re-sent it against
    ``other``, a lower-priority NAME), ``lost`` (``other``, a higher-priority NAME, took
    ``address``), ``cannot_claim`` (no address left, or not arbitrary-address capable).
    """

    t: float
    kind: str
    address: int
    other: Name | None = None

    def as_dict(self) -> dict:
        return {"t": self.t, "kind": self.kind, "address": self.address,
                "other_name": None if self.other is None else f"0x{self.other.value:016X}"}


class Step(NamedTuple):
    """What one call of :class:`AddressClaimer` gives: frames to send, events recorded."""

    frames: list[Frame]
    events: list[ClaimEvent]


def address_claimed(name: Name, source_address: int,
                    destination_address: int = GLOBAL_ADDRESS) -> Frame:
    """The Address Claimed frame (priority 6) of ``name`` from ``source_address``; from
    254 it is Cannot Claim Address."""
    return Frame(frame_id(PGN_ADDRESS_CLAIMED, source_address, destination_address),
                 name.to_bytes())


def request(pgn: int, source_address: int,
            destination_address: int = GLOBAL_ADDRESS) -> Frame:
    """A Request (PGN 59904, priority 6) for ``pgn``."""
    return Frame(frame_id(PGN_REQUEST, source_address, destination_address),
                 pgn.to_bytes(3, "little"))


class AckControl(IntEnum):
    """The Acknowledgement's control byte (J1939-21)."""

    ACK = 0
    NACK = 1
    ACCESS_DENIED = 2
    CANNOT_RESPOND = 3


def acknowledgement(control: AckControl, pgn: int, source_address: int,
                    requester: int) -> Frame:
    """The Acknowledgement (PGN 59392, priority 6) of ``requester``'s request for ``pgn``,
    from ``source_address`` to the global address (as J1939-21 sends it: the requester
    is named in byte 5)."""
    return Frame(frame_id(PGN_ACKNOWLEDGEMENT, source_address, GLOBAL_ADDRESS),
                 bytes([control, 0xFF, 0xFF, 0xFF, requester]) + pgn.to_bytes(3, "little"))


@dataclass
class AddressClaimer:
    """A node's address claim after J1939-81: claim, defend, give up, answer requests.

    Pure: the node feeds it every received frame with its time and sends what it
    returns. ``address_range`` is where an arbitrary-address-capable NAME looks for a new
    address when it loses its own (by default 128..247, J1939's self-configurable
    range); the preferred address need not be in it.

    Left out of J1939-81: the pseudo-random 0..153 ms delay before a Cannot Claim that
    answers a request (the frame is returned at once), and the claims of nodes that
    later fall silent (an address once claimed by another stays taken).
    """

    name: Name
    preferred_address: int
    address_range: range = range(128, 248)
    state: ClaimState = ClaimState.IDLE
    address: int = NULL_ADDRESS
    claimed_at: float | None = None
    events: list[ClaimEvent] = field(default_factory=list)
    #: The other NAMEs seen, by the address they claimed.
    others: dict[int, Name] = field(default_factory=dict)

    def __post_init__(self) -> None:
        if not 0 <= self.preferred_address <= 253:
            raise ValueError(f"a claimable address is 0..253, got {self.preferred_address}")

    def start(self, t: float) -> Step:
        """Claim the preferred address at ``t`` (s)."""
        self.others.clear()
        return self._claim(self.preferred_address, t)

    def address_usable(self, t: float) -> bool:
        """Whether the node may send from :attr:`address` at ``t`` (s): it holds it and
        ``CLAIM_WAIT_S`` have passed since its claim."""
        return (self.state is ClaimState.CLAIMED and self.claimed_at is not None
                and t - self.claimed_at >= CLAIM_WAIT_S - 1e-9)

    def on_frame(self, frame_id_: int, data: bytes, t: float) -> Step:
        """React to a received frame at ``t`` (s): an Address Claimed, or a Request.

        A Request for Address Claimed, to everyone or to this address, is answered with
        the claim (Cannot Claim where none is held); a Request to this address for any
        other PGN with a NACK once the address may be used (the node answers no other
        request on demand), a global one with nothing (J1939-21: no NACK to a global
        request). Other frames give nothing."""
        if self.state is ClaimState.IDLE:
            return Step([], [])
        i = parse_id(frame_id_)
        if i.pgn == PGN_ADDRESS_CLAIMED and len(data) == 8:
            return self._on_claim(i.source_address, Name.from_bytes(bytes(data)), t)
        if i.pgn != PGN_REQUEST or len(data) < 3:
            return Step([], [])
        asked = int.from_bytes(bytes(data[:3]), "little")
        to_us = i.destination_address == self.address and self.state is ClaimState.CLAIMED
        if asked == PGN_ADDRESS_CLAIMED and (to_us or i.destination_address == GLOBAL_ADDRESS):
            return Step([address_claimed(self.name, self.address)], [])
        if to_us and i.source_address != self.address and self.address_usable(t):
            return Step([acknowledgement(AckControl.NACK, asked, self.address,
                                         i.source_address)], [])
        return Step([], [])

    def _on_claim(self, source: int, other: Name, t: float) -> Step:
        if other == self.name or source == NULL_ADDRESS:
            return Step([], [])  # our own frame echoed back, or someone's Cannot Claim
        for a in [a for a, n in self.others.items() if n == other]:
            del self.others[a]  # that NAME moved
        self.others[source] = other
        if self.state is not ClaimState.CLAIMED or source != self.address:
            return Step([], [])
        if self.name < other:
            ev = ClaimEvent(t, "defended", self.address, other)
            self.events.append(ev)
            return Step([address_claimed(self.name, self.address)], [ev])
        lost = ClaimEvent(t, "lost", self.address, other)
        self.events.append(lost)
        step = self._claim(self._next_free(), t)
        return Step(step.frames, [lost, *step.events])

    def _next_free(self) -> int | None:
        if not self.name.arbitrary_address_capable:
            return None
        candidates = list(self.address_range)
        if self.address in candidates:  # search on from the lost address, wrapping round
            k = candidates.index(self.address) + 1
            candidates = candidates[k:] + candidates[:k]
        return next((a for a in candidates if a not in self.others and a <= 253), None)

    def _claim(self, address: int | None, t: float) -> Step:
        if address is None:
            self.state, self.address, self.claimed_at = (ClaimState.CANNOT_CLAIM,
                                                         NULL_ADDRESS, None)
            ev = ClaimEvent(t, "cannot_claim", NULL_ADDRESS)
        else:
            self.state, self.address, self.claimed_at = ClaimState.CLAIMED, address, t
            ev = ClaimEvent(t, "claimed", address)
        self.events.append(ev)
        return Step([address_claimed(self.name, self.address)], [ev])


# --- Auxiliary valve messages (ISO 11783-7) --------------------------------------------

class AuxValveState(IntEnum):
    """Valve state of AVC (command) and AVEF (measured), 4 bits."""

    BLOCKED = 0
    EXTEND = 1
    RETRACT = 2
    FLOAT = 3
    ERROR = 14          # AVEF only
    NOT_AVAILABLE = 15  # AVEF "not available"; in AVC "don't care"


class FailSafeMode(IntEnum):
    """What the valve does when its commands stop, 2 bits."""

    BLOCK = 0
    FLOAT = 1
    DONT_CARE = 3


class ResolutionMode(IntEnum):
    """AVC byte 2 bits 1-2: whether the extended-resolution port flow is valid."""

    STANDARD = 0
    EXTENDED = 1
    DONT_CARE = 3


class LimitStatus(IntEnum):
    """AVEF flow limit status, 3 bits."""

    NOT_LIMITED = 0
    OPERATOR_LIMITED = 1
    LIMITED_HIGH = 2
    LIMITED_LOW = 3
    NON_RECOVERABLE_FAULT = 6
    NOT_AVAILABLE = 7


#: AVC port flow (byte 1), % per bit; 250 is 100 %.
AVC_FLOW_RESOLUTION = 0.4
#: AVC extended-resolution port flow (bytes 4-5), % per bit; 64000 is 100 %.
AVC_EXT_FLOW_RESOLUTION = 0.0015625
#: AVEF estimated port flows (bytes 1-2): % per bit and offset (%).
AVEF_FLOW_RESOLUTION, AVEF_FLOW_OFFSET = 1.0, -125.0

_FULL_STD = round(100 / AVC_FLOW_RESOLUTION)  # 250


def avc_pgn(valve: int) -> int:
    """The AVC PGN of valve ``valve`` (0..15)."""
    return PGN_AVC + _valve_number(valve)


def avef_pgn(valve: int) -> int:
    """The AVEF PGN of valve ``valve`` (0..15)."""
    return PGN_AVEF + _valve_number(valve)


def _valve_number(valve: int) -> int:
    if not 0 <= valve <= 15:
        raise ValueError(f"ISO 11783-7 numbers auxiliary valves 0..15, got {valve}")
    return valve


def _state_of(fraction: float) -> AuxValveState:
    return (AuxValveState.EXTEND if fraction > 0 else AuxValveState.RETRACT if fraction < 0
            else AuxValveState.BLOCKED)


def _signed(state: AuxValveState, flow_fraction: float) -> float:
    return {AuxValveState.EXTEND: flow_fraction, AuxValveState.RETRACT: -flow_fraction}.get(
        state, 0.0)


@dataclass(frozen=True)
class AuxValveCommand:
    """A decoded AVC: port flow (% of full flow, 0..100; None when "not available"),
    valve state, fail-safe mode, resolution mode."""

    port_flow_percent: float | None
    state: AuxValveState
    fail_safe: FailSafeMode
    resolution: ResolutionMode

    @property
    def command_fraction(self) -> float:
        """The signed command, -1..1 of full flow (+ extend); 0 when blocked or float."""
        return _signed(self.state, (self.port_flow_percent or 0.0) / 100.0)


def encode_avc(command_fraction: float | None, fail_safe: FailSafeMode = FailSafeMode.BLOCK,
               *, stop: bool = False, extended: bool = True) -> bytes:
    """The 8 data bytes of an Auxiliary Valve Command.

    Parameters
    ----------
    command_fraction : float or None
        Signed command, -1..1 of full flow: + extend, - retract; clamped to +-1. None (a
        null command) or a non-finite value gives neutral: blocked, flow 0.
    fail_safe : FailSafeMode
        What the valve does when commands stop (block or float).
    stop : bool
        Blocked, flow 0, whatever the command (AVC has no state of its own for a stop).
    extended : bool
        Send the extended-resolution flow (bytes 4-5, 0.0015625 %) as well as byte 1
        (0.4 %); without it bytes 4-5 are "not available".

    A command that rounds to no flow at the resolution sent is blocked too. Float is
    never commanded: it connects both ports to tank, and a loaded boom would sink.
    """
    c = 0.0 if (stop or command_fraction is None or not math.isfinite(command_fraction)) \
        else max(-1.0, min(1.0, float(command_fraction)))
    percent = 100.0 * abs(c)  # raw = round(percent / resolution), as cantools rounds
    ext = round(percent / AVC_EXT_FLOW_RESOLUTION)
    std = round(percent / AVC_FLOW_RESOLUTION)
    state = _state_of(c) if (ext if extended else std) else AuxValveState.BLOCKED
    if state is AuxValveState.BLOCKED:
        ext = std = 0
    mode = ResolutionMode.EXTENDED if extended else ResolutionMode.STANDARD
    ext_bytes = ext.to_bytes(2, "little") if extended else b"\xff\xff"
    return bytes((std, 0xFC | mode, (int(fail_safe) << 6) | 0x30 | state)) + ext_bytes \
        + b"\xff\xff\xff"


def decode_avc(data: bytes) -> AuxValveCommand:
    """An Auxiliary Valve Command's 8 bytes; the extended-resolution flow where byte 2
    says it is valid (and it is not "not available"), else byte 1.

    Raises
    ------
    ValueError
        Not 8 bytes.
    """
    if len(data) != 8:
        raise ValueError(f"an AVC is 8 bytes, got {len(data)}")
    mode = _enum(ResolutionMode, data[1] & 0x03, ResolutionMode.DONT_CARE)
    ext = int.from_bytes(bytes(data[3:5]), "little")
    flow: float | None = None
    if mode is ResolutionMode.EXTENDED and ext <= 0xFAFF:
        flow = min(ext * AVC_EXT_FLOW_RESOLUTION, 100.0)
    elif data[0] <= _FULL_STD:
        flow = data[0] * AVC_FLOW_RESOLUTION
    state = _enum(AuxValveState, data[2] & 0x0F, AuxValveState.NOT_AVAILABLE)
    return AuxValveCommand(flow, state, _enum(FailSafeMode, data[2] >> 6,
                                              FailSafeMode.DONT_CARE), mode)


_E = TypeVar("_E", bound=IntEnum)


def _enum(kind: type[_E], raw: int, reserved: _E) -> _E:
    """``kind(raw)``, or ``reserved`` for a value the standard reserves."""
    try:
        return kind(raw)
    except ValueError:
        return reserved


@dataclass(frozen=True)
class AuxValveEstimatedFlow:
    """A decoded AVEF: estimated flow out of each port (%: 100 full flow out, -100 full
    flow back; None when not available), state, fail-safe mode, limit status."""

    extend_flow_percent: float | None
    retract_flow_percent: float | None
    state: AuxValveState
    fail_safe: FailSafeMode
    limit: LimitStatus

    @property
    def flow_fraction(self) -> float:
        """The signed flow, -1..1 of full flow (+ extend), from the port the valve feeds;
        0 when blocked, floating or not available."""
        port = (self.extend_flow_percent if self.state is AuxValveState.EXTEND
                else self.retract_flow_percent)
        return 0.0 if port is None else _signed(self.state, abs(port) / 100.0)


def encode_avef(flow_fraction: float, fail_safe: FailSafeMode = FailSafeMode.BLOCK, *,
                state: AuxValveState | None = None,
                limit: LimitStatus = LimitStatus.NOT_LIMITED) -> bytes:
    """The 8 data bytes of an Auxiliary Valve Estimated Flow.

    Parameters
    ----------
    flow_fraction : float
        Signed estimated flow, -1..1 of full flow (+ extend; clamped to +-1.25): extending
        at ``f`` the extend port gives +100 f % and the retract port -100 f %.
    fail_safe : FailSafeMode
        The fail-safe mode the valve holds.
    state : AuxValveState, optional
        By default from the sign of the flow (blocked at 0); a blocked or floating state
        sends flows of 0.
    limit : LimitStatus
        The flow limit status.
    """
    f = max(-1.25, min(1.25, float(flow_fraction))) if math.isfinite(flow_fraction) else 0.0
    state = _state_of(f) if state is None else AuxValveState(state)
    if state not in (AuxValveState.EXTEND, AuxValveState.RETRACT):
        f = 0.0
    ext = round(100.0 * f - AVEF_FLOW_OFFSET)
    ret = round(-100.0 * f - AVEF_FLOW_OFFSET)
    return bytes((ext, ret, (int(fail_safe) << 6) | 0x30 | state,
                  (int(limit) << 5) | 0x1F)) + b"\xff\xff\xff\xff"


def decode_avef(data: bytes) -> AuxValveEstimatedFlow:
    """An Auxiliary Valve Estimated Flow's 8 bytes (flows above 250 raw, J1939's error
    and not-available values, decode to None).

    Raises
    ------
    ValueError
        Not 8 bytes.
    """
    if len(data) != 8:
        raise ValueError(f"an AVEF is 8 bytes, got {len(data)}")

    def flow(raw: int) -> float | None:
        return None if raw > 250 else raw * AVEF_FLOW_RESOLUTION + AVEF_FLOW_OFFSET

    return AuxValveEstimatedFlow(
        flow(data[0]), flow(data[1]),
        _enum(AuxValveState, data[2] & 0x0F, AuxValveState.NOT_AVAILABLE),
        _enum(FailSafeMode, data[2] >> 6, FailSafeMode.DONT_CARE),
        _enum(LimitStatus, data[3] >> 5, LimitStatus.NOT_AVAILABLE))


# --- DM1 (J1939-73) --------------------------------------------------------------------

class Lamp(IntEnum):
    """A DM1 lamp's status (2 bits)."""

    OFF = 0
    ON = 1
    NOT_AVAILABLE = 3


@dataclass(frozen=True)
class Lamps:
    """DM1 byte 1 (bits 8-7 malfunction indicator, 6-5 red stop, 4-3 amber warning, 2-1
    protect) and byte 2, the same lamps' flash (0 slow, 1 fast, 3 do not flash)."""

    malfunction: Lamp = Lamp.OFF
    red_stop: Lamp = Lamp.OFF
    amber_warning: Lamp = Lamp.OFF
    protect: Lamp = Lamp.OFF
    flash: int = 0xFF

    def to_bytes(self) -> bytes:
        return bytes(((self.malfunction << 6) | (self.red_stop << 4)
                      | (self.amber_warning << 2) | self.protect, self.flash & 0xFF))

    @classmethod
    def from_bytes(cls, data: bytes) -> "Lamps":
        b = data[0]
        return cls(*(_enum(Lamp, (b >> k) & 3, Lamp.NOT_AVAILABLE) for k in (6, 4, 2, 0)),
                   flash=data[1])


@dataclass(frozen=True)
class Dtc:
    """A diagnostic trouble code: SPN (19 bits), FMI (5 bits), occurrence count (7 bits),
    in conversion method version 4 (``cm`` 0)."""

    spn: int
    fmi: int
    occurrences: int = 1
    cm: int = 0

    def __post_init__(self) -> None:
        for name, v, width in (("SPN", self.spn, 19), ("FMI", self.fmi, 5), ("CM", self.cm, 1),
                               ("occurrence count", self.occurrences, 7)):
            if not 0 <= v < 1 << width:
                raise ValueError(f"a DTC's {name} is {width} bits, got {v}")

    def to_bytes(self) -> bytes:
        return bytes((self.spn & 0xFF, (self.spn >> 8) & 0xFF, ((self.spn >> 16) << 5)
                      | self.fmi, (self.cm << 7) | self.occurrences))

    @classmethod
    def from_bytes(cls, b: bytes) -> "Dtc":
        return cls(b[0] | (b[1] << 8) | ((b[2] >> 5) << 16), b[2] & 0x1F, b[3] & 0x7F,
                   b[3] >> 7)


@dataclass(frozen=True)
class Dm1:
    """A decoded DM1: lamps and the active DTCs (none when all is well)."""

    lamps: Lamps
    dtcs: tuple[Dtc, ...]


def encode_dm1(lamps: Lamps, dtcs: tuple[Dtc, ...] | list[Dtc] = ()) -> bytes:
    """DM1's data: 8 bytes for none or one DTC (no DTC: SPN 0, FMI 0, count 0; bytes 7-8
    all ones), else ``2 + 4 n`` bytes, which need the transport protocol (BAM, J1939-21):
    this module builds the payload, not the TP.CM / TP.DT frames."""
    body = b"".join(d.to_bytes() for d in dtcs) if dtcs else bytes(4)
    data = lamps.to_bytes() + body
    return data + b"\xff\xff" if len(data) == 6 else data


def decode_dm1(data: bytes) -> Dm1:
    """DM1's data, single frame (8 bytes) or reassembled (``2 + 4 n``); the all-zero DTC
    of "no active fault" and the padding give no DTC.

    Raises
    ------
    ValueError
        Fewer than 6 bytes.
    """
    if len(data) < 6:
        raise ValueError(f"a DM1 has at least 6 bytes, got {len(data)}")
    dtcs = []
    for k in range(2, len(data) - 3, 4):
        chunk = bytes(data[k:k + 4])
        if chunk in (bytes(4), b"\xff\xff\xff\xff"):
            continue
        dtcs.append(Dtc.from_bytes(chunk))
    return Dm1(Lamps.from_bytes(bytes(data[:2])), tuple(dtcs))
