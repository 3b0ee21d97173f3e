"""The gateway's only place where CAN frames are built and parsed, from the DBC.

Every cyclic frame of ``dbc/hydraulic_hil.dbc`` is E2E-protected after AUTOSAR profile 2
(:mod:`hydraulic_hil_dbc.e2e`, the rule both processes share): byte 0 is CRC-8/AUTOSAR
over bytes 1..7 and the message's data-ID list at the alive counter in the low nibble
of byte 1; each message has its own data ID (the DBC's ``E2EDataID``), so a frame
replayed under another ID or counter fails its CRC, and a DBC where two messages share
one is refused when it is loaded. Decoding is pure: bytes in, a frozen record or a
:class:`FrameError` out; checking counters over time is :mod:`gateway.timing`'s job.
"""

from __future__ import annotations

import math
import struct
from dataclasses import dataclass
from pathlib import Path
from typing import Any, Callable

import cantools
import numpy as np
from numba import njit, typeof

from hydraulic_hil_dbc import cycle_time_s, signal_problem
from hydraulic_hil_dbc.e2e import COUNTER_MASK
from hydraulic_hil_dbc import e2e, j1939
from hydraulic_hil_dbc.profile import SETPOINTS
from hydraulic_hil_dbc.values import CommandMode, PARAMETER_NAMES, ValveState

from .config import ConfigError, GatewayError
from .profile import (DEFAULT_DBC, PROJECT_MESSAGES, DeviceProfile,  # noqa: F401  (DEFAULT_DBC,
                      SignalMap, default_profile, load_dbc, load_profile,  # load_dbc: the
                      raw_range)  # callers' names for them)

_STATUS_SIGNALS = PROJECT_MESSAGES["GatewayStatus"]
_FLOAT32 = struct.Struct("<f")


class FrameError(GatewayError):
    """A received frame cannot be used; ``counted_as`` names the count it is booked
    under (the node's and the log reader's)."""

    counted_as = "malformed_frames"


class UnknownFrameError(FrameError):
    counted_as = "unknown_frames"


class LengthError(FrameError):
    counted_as = "wrong_dlc"


class CrcError(FrameError):
    counted_as = "crc_errors"


class CounterError(FrameError):
    """A device's alive counter did not move: the frame is a repeat."""

    counted_as = "alive_counter_repeats"


def e2e_crc(frame_id: int, data: bytes | bytearray) -> int:
    """The E2E CRC of an 8-byte frame under ``frame_id``'s default data ID (the folded
    ID, which the project's DBCs keep); a codec uses its DBC's (:attr:`GatewayCodec.e2e`)."""
    return e2e.crc(e2e.folded_data_id(frame_id), data)


def protect(frame_id: int, payload: bytearray, counter: int) -> bytes:
    """Set the alive counter and the CRC of an 8-byte payload, in place, under the
    default data ID (:func:`e2e_crc`); return bytes."""
    return e2e.protect(e2e.folded_data_id(frame_id), payload, counter)


def crc_ok(frame_id: int, data: bytes) -> bool:
    """Whether byte 0 is the E2E CRC of the rest, under the default data ID."""
    return e2e.crc(e2e.folded_data_id(frame_id), data) == data[0]


def crc_ok_columns(frame_id: int, data: np.ndarray) -> np.ndarray:
    """:func:`crc_ok` for many frames at once: ``data`` is ``(n, 8)`` uint8, one frame a
    row; returns a boolean array (the same CRC-8/AUTOSAR, table-driven in numpy)."""
    return e2e.ok_columns(e2e.folded_data_id(frame_id), data)


def decode_columns(message: cantools.database.can.Message, data: np.ndarray,
                   names: tuple[str, ...] | None = None) -> dict[str, np.ndarray]:
    """Decode many frames of one message at once, as cantools decodes one.

    Parameters
    ----------
    message : cantools Message
        Its signals' layout (start bit, length, byte order, sign, float or integer,
        scale and offset) is read from the DBC; any layout cantools accepts for a frame
        of up to 8 bytes works.
    data : ndarray, shape (n, 8), uint8
        One frame's payload a row, zero-padded to 8 bytes.
    names : tuple of str, optional
        The signals to decode (default all).

    Returns
    -------
    dict
        Signal name -> float64 array of physical values (raw times scale plus offset);
        multiplexed signals are decoded in every row, whatever the multiplexer says.
    """
    rows = np.ascontiguousarray(data, dtype=np.uint8)
    little = rows.view("<u8").ravel()
    big = None
    out = {}
    for sig in message.signals:
        if names is not None and sig.name not in names:
            continue
        n = sig.length
        mask = np.uint64((1 << n) - 1)
        if sig.byte_order == "little_endian":
            raw = (little >> np.uint64(sig.start)) & mask
        else:  # Motorola: start is the MSB in the DBC's sawtooth numbering
            if big is None:
                big = rows.view(">u8").ravel()
            msb = (sig.start // 8) * 8 + (7 - sig.start % 8)
            raw = (big >> np.uint64(64 - msb - n)) & mask
        if sig.is_float:
            value = raw.astype(np.uint32).view(np.float32) if n == 32 else raw.view(np.float64)
            with np.errstate(invalid="ignore"):  # signalling NaNs stay NaN
                value = value.astype(np.float64)
        elif sig.is_signed:
            value = raw.astype(np.int64)
            value = np.where(value >= 1 << (n - 1), value - (1 << n), value).astype(np.float64)
        else:
            value = raw.astype(np.float64)
        out[sig.name] = value * sig.scale + sig.offset
    return out


class FrameLayout:
    """A message's signals as shifts and masks of its payload read as one integer.

    Built from the DBC (start bit, length, byte order, sign, integer or IEEE float,
    scale and offset, as cantools reads them); encodes and decodes exactly as cantools
    does (a test holds them equal byte for byte), in a fraction of the time: this is
    the per-frame path of the loop. Multiplexed signals are encoded and decoded as named,
    whatever the multiplexer says.
    """

    def __init__(self, message: cantools.database.can.Message) -> None:
        """Raises :class:`ConfigError` naming the message and signal where a signal is
        none a codec can carry (a factor of 0, a float of other than 32 or 64 bits:
        :func:`hydraulic_hil_dbc.signal_problem`; :func:`read_dbc` refuses such a
        file first)."""
        why = signal_problem(message)
        if why is not None:
            raise ConfigError(f"message {message.name}: {why}")
        self.length = message.length
        nbits = 8 * message.length
        self.fields: dict[str, tuple] = {}
        for sig in message.signals:
            n = sig.length
            if sig.byte_order == "little_endian":
                shift, big = sig.start, False
            else:  # Motorola: start is the MSB in the DBC's sawtooth numbering
                shift, big = nbits - ((sig.start // 8) * 8 + (7 - sig.start % 8)) - n, True
            kind = 2 if sig.is_float else (1 if sig.is_signed else 0)
            self.fields[sig.name] = (shift, (1 << n) - 1, n, kind, big, float(sig.scale),
                                     float(sig.offset))

    def decoder(self, *names: str) -> Callable[[bytes], list[float]]:
        """A function from a payload to the physical values of ``names``, in order."""
        spec = []
        for name in names:
            shift, mask, n, kind, is_big, scale, offset = self.fields[name]
            sign = 1 << (n - 1) if kind == 1 else 0  # two's complement: subtract mask + 1
            spec.append((shift, mask, sign, n if kind == 2 else 0, is_big, scale, offset))
        any_big = any(f[4] for f in spec)
        unpack = {32: struct.Struct("<f").unpack, 64: struct.Struct("<d").unpack}

        def decode(data: bytes) -> list[float]:
            little = int.from_bytes(data, "little")
            big = int.from_bytes(data, "big") if any_big else 0
            out = []
            for shift, mask, sign, float_bits, is_big, scale, offset in spec:
                raw = ((big if is_big else little) >> shift) & mask
                if raw & sign:
                    raw -= mask + 1
                elif float_bits:
                    raw = unpack[float_bits](raw.to_bytes(float_bits // 8, "little"))[0]
                out.append(raw * scale + offset)
            return out

        return decode

    def packed(self, names: tuple[str, ...], data_id: int = -1,
               float_bits: bool = False) -> PackedSignals | None:
        """``names`` for the compiled :func:`read_frame` and :func:`write_frame`
        (``data_id`` >= 0: with the E2E check and protection), or None where they do
        not apply: a payload over 8 bytes, an IEEE float signal or one wider than a
        double's 53-bit mantissa (the Python path serves those). With ``float_bits`` a
        32-bit float signal is taken as its raw bits (what ``struct`` packs it to, an
        unsigned integer), for the caller to convert."""
        rows = [self.fields[n] for n in names]
        if self.length > 8 or any((kind == 2 and not (float_bits and n == 32)) or n > 53
                                  for _, _, n, kind, *_ in rows):
            return None
        spec = np.array([(shift, n, kind == 1, big) for shift, _, n, kind, big, _, _ in rows],
                        dtype=np.int64).reshape(len(rows), 4)
        gains = np.array([(1.0, 0.0) if kind == 2 else (scale, offset)
                          for _, _, _, kind, _, scale, offset in rows],
                         dtype=np.float64).reshape(len(rows), 2)
        return PackedSignals(self.length, data_id, spec, gains)

    def encode(self, values: dict[str, float]) -> bytearray:
        """The payload carrying ``values`` (physical); signals not named are zero. A
        value beyond what a signal's bits hold is saturated to them, never wrapped (the
        DBC's range is the caller's: :meth:`GatewayCodec.command_as_sent`); an integer
        on a signal of scale 1 and offset 0 is packed exactly, at any width."""
        little = big = 0
        for name, v in values.items():
            shift, mask, n, kind, is_big, scale, offset = self.fields[name]
            if kind == 2:
                raw = int.from_bytes(struct.pack("<f" if n == 32 else "<d", v), "little")
            else:
                lo, hi = (-(mask + 1) >> 1, mask >> 1) if kind == 1 else (0, mask)
                if isinstance(v, int) and scale == 1.0 and offset == 0.0:
                    raw = v
                elif math.isfinite(v):
                    raw = (v - offset) / scale
                    raw = round(min(max(raw, lo), hi)) if math.isfinite(raw) else 0
                else:
                    raw = hi if v > 0 else lo if v < 0 else 0  # +-inf saturate, NaN is 0
                raw = min(max(raw, lo), hi) & mask
            if is_big:
                big |= raw << shift
            else:
                little |= raw << shift
        if big:
            little |= int.from_bytes(big.to_bytes(self.length, "big"), "little")
        return bytearray(little.to_bytes(self.length, "little"))


#: What :func:`read_frame` says of a payload: unpacked, or refused for its length or CRC.
READ_OK, READ_LENGTH, READ_CRC = 0, 1, 2
_ALL_ONES = np.uint64(0xFFFFFFFFFFFFFFFF)


@njit(cache=True)
def _words(data, length: int) -> tuple:  # pragma: no cover - compiled
    """A payload of up to 8 bytes as one unsigned integer, little- and big-endian."""
    little = np.uint64(0)
    big = np.uint64(0)
    for i in range(length):
        b = np.uint64(data[i])
        little |= b << np.uint64(8 * i)
        big = (big << np.uint64(8)) | b
    return little, big


@njit(cache=True)
def read_frame(data, length: int, data_id: int, spec: np.ndarray, gains: np.ndarray,
               out: np.ndarray) -> int:  # pragma: no cover - compiled
    """Check a payload and unpack its signals into ``out`` (physical values), in one
    compiled call: :meth:`FrameLayout.decoder`'s arithmetic, after the length and (with
    ``data_id`` >= 0) the E2E CRC. ``spec`` rows are ``(shift, bits, signed, big)``,
    ``gains`` rows ``(scale, offset)`` (:meth:`FrameLayout.packed`). Returns
    :data:`READ_OK`, :data:`READ_LENGTH` or :data:`READ_CRC`."""
    if len(data) != length:
        return READ_LENGTH
    if data_id >= 0 and e2e.crc_compiled(e2e.CRC8_TABLE, data_id, data) != data[0]:
        return READ_CRC
    little, big = _words(data, length)
    for j in range(spec.shape[0]):
        n = np.uint64(spec[j, 1])
        mask = _ALL_ONES >> (np.uint64(64) - n)
        raw = ((big if spec[j, 3] else little) >> np.uint64(spec[j, 0])) & mask
        if spec[j, 2] and (raw >> (n - np.uint64(1))) & np.uint64(1):
            value = float(np.int64(raw | ~mask))  # two's complement, sign-extended
        else:
            value = float(raw)
        out[j] = value * gains[j, 0] + gains[j, 1]
    return READ_OK


@njit(cache=True)
def write_frame(length: int, data_id: int, counter: int, spec: np.ndarray,
                gains: np.ndarray, values: np.ndarray,
                out: np.ndarray) -> None:  # pragma: no cover - compiled
    """Pack physical ``values`` into ``out`` (uint8, ``length`` bytes; signals not named
    are zero) as :meth:`FrameLayout.encode` does (rounded half to even, as Python's
    ``round``; saturated to what each signal's bits hold), then with ``data_id`` >= 0 set the alive counter and the E2E CRC as
    :func:`hydraulic_hil_dbc.e2e.protect` does."""
    little = np.uint64(0)
    big = np.uint64(0)
    for j in range(spec.shape[0]):
        n = spec[j, 1]
        mask = _ALL_ONES >> (np.uint64(64) - np.uint64(n))
        # saturated to what the bits hold (signed or not), never wrapped; NaN is 0
        lo = -float(np.int64(1) << (n - 1)) if spec[j, 2] else 0.0
        hi = float(np.int64(1) << (n - 1)) - 1.0 if spec[j, 2] else float(mask)
        x = np.rint((values[j] - gains[j, 1]) / gains[j, 0])
        x = 0.0 if math.isnan(x) else min(max(x, lo), hi)
        raw = np.uint64(np.int64(x)) & mask
        if spec[j, 3]:
            big |= raw << np.uint64(spec[j, 0])
        else:
            little |= raw << np.uint64(spec[j, 0])
    for i in range(length):  # the big-endian word's byte i is its byte (length - 1 - i)
        b = (big >> np.uint64(8 * (length - 1 - i))) & np.uint64(0xFF)
        out[i] = np.uint8(((little >> np.uint64(8 * i)) & np.uint64(0xFF)) | b)
    if data_id >= 0:
        out[1] = (out[1] & 0xF0) | (counter & COUNTER_MASK)
        out[0] = e2e.crc_compiled(e2e.CRC8_TABLE, data_id, out)


def entry_point(compiled: Callable, *args: Any) -> Callable:
    """``compiled`` (a numba function) called once on ``args``, compiling it or loading
    it from numba's cache; then its compiled code for those arguments' types, to be
    called past numba's dispatcher, which types every argument at each call (0.45 us of
    the sample kernel's 1.5 us): for calls whose arguments never change type."""
    compiled(*args)
    return compiled.overloads[tuple(typeof(a) for a in args)].entry_point


class PackedSignals:
    """Some signals of one message in the arrays :func:`read_frame` and
    :func:`write_frame` take: the loop's frames read and written in one compiled call."""

    def __init__(self, length: int, data_id: int, spec: np.ndarray, gains: np.ndarray) -> None:
        self.length, self.data_id, self.spec, self.gains = length, data_id, spec, gains
        self._out = np.zeros(spec.shape[0])
        self._frame = np.zeros(length, dtype=np.uint8)
        # Compiled (or loaded from numba's cache) now, not in the loop.
        self._read = entry_point(read_frame, bytes(length), length, data_id, spec, gains,
                                 self._out)
        self._write = entry_point(write_frame, length, data_id, 0, spec, gains, self._out,
                                  self._frame)

    def read(self, data: bytes) -> tuple[int, list[float]]:
        """``(status, values)``: :func:`read_frame` on ``data``."""
        status = self._read(data, self.length, self.data_id, self.spec, self.gains, self._out)
        return status, self._out.tolist()

    def write(self, values: np.ndarray, counter: int = 0) -> bytes:
        """The payload of ``values`` (in the order of the names), protected when the
        message is."""
        self._write(self.length, self.data_id, counter, self.spec, self.gains, values,
                    self._frame)
        return self._frame.tobytes()


@dataclass(frozen=True)
class EncoderFrame:
    counter: int
    angle_rad: float
    velocity_rad_s: float | None


@dataclass(frozen=True)
class PressureFrame:
    counter: int
    pressure_a_pa: float
    pressure_b_pa: float
    pressure_supply_pa: float | None  # None: the profile maps no supply transmitter


@dataclass(frozen=True)
class ValveStatusFrame:
    counter: int
    state: int
    lockstep: bool
    spool_position_v: float


@dataclass(frozen=True)
class TruthFrame:
    counter: int
    index: int
    value: float


@dataclass(frozen=True)
class StopRequestFrame:
    """An operator's or supervisor's request to stop (the DBC's optional StopRequest)."""

    counter: int
    reason: int


@dataclass(frozen=True)
class PlantClockFrame:
    """The plant's clock, where a message of its own says it (J1939: the emulator's
    EmulatorClock): lockstep or real time."""

    lockstep: bool


@dataclass(frozen=True)
class DiagnosticFrame:
    """A J1939 DM1 from the valve: its active trouble codes, ``(SPN, FMI, occurrence
    count)`` each; none when all is well."""

    dtcs: tuple[tuple[int, int, int], ...]


@dataclass(frozen=True)
class SetpointFrame:
    """A setpoint from an operator's joystick or a planner: the profile's
    ``setpoint_angle`` (rad) or ``setpoint_velocity`` (rad/s, positive lifting);
    ``counter`` None where the message has none."""

    counter: int | None
    value: float


Decoded = (EncoderFrame | PressureFrame | ValveStatusFrame | TruthFrame | StopRequestFrame
           | PlantClockFrame | DiagnosticFrame | SetpointFrame)


@dataclass(frozen=True)
class CommandFrame:
    """The gateway's valve command as another listener reads it (``gateway monitor``);
    ``mode`` is CommandMode.NULL/CONTROL/STOP (None when the profile maps no mode or the
    value is none of the three), ``source_counter`` None when not mapped."""

    counter: int | None
    mode: int | None
    command_v: float
    source_counter: int | None


@dataclass(frozen=True)
class GatewayStatusFrame:
    """The gateway's GatewayStatus: mode (``timing.MODE_*``), fault flags
    (``timing.FLAG_*``), counters since start and the largest compute time."""

    counter: int
    mode: int
    fault_flags: int
    safe_state_entries: int
    deadline_misses: int
    compute_time_max_s: float


@dataclass(frozen=True)
class EstimateFrame:
    """One online estimate: ``value`` of theta[``index``]
    (:class:`hydraulic_hil_dbc.values.Parameter`)."""

    counter: int
    index: int
    value: float


OwnDecoded = CommandFrame | GatewayStatusFrame | EstimateFrame


class GatewayCodec:
    """Decode what the devices send; encode what the gateway sends (dispatch by CAN ID).

    ``profile`` (a :class:`~gateway.profile.DeviceProfile`) says which messages and
    signals carry the angle, the pressures, the valve's status and command, in which
    units and with which integrity check; the default is the project's own profile on
    ``db``. The records are in SI units whatever the profile.
    """

    def __init__(self, db: cantools.database.can.Database,
                 profile: "DeviceProfile | None" = None, compiled: bool = True) -> None:
        """``compiled``: the loop's frames (the sensors' and the command) read and written
        by :func:`read_frame` and :func:`write_frame` where they apply; False keeps
        them on the Python path (:class:`FrameLayout`), which gives the same bytes and
        values (``tests/test_codec.py`` holds them equal on a recorded run)."""

        self.db = db
        self.compiled = compiled
        self.profile = p = profile if profile is not None else default_profile(db)
        names = {msg.name for msg in db.messages}
        m = db.get_message_by_name
        opt = lambda name: m(name) if name in names else None  # noqa: E731
        inp, out = p.inputs, p.outputs
        self.command = m(out["valve_command"].message)
        self.encoder = m(inp["angle"].message)
        self.pressures = m(inp["pressure_a"].message)
        self.valve_status = m(inp["spool_position"].message) if "spool_position" in inp else None
        #: The J1939 node's spec (the profile's ``[j1939]``), None on other buses.
        self.j1939 = p.j1939
        # J1939: frames are matched by (PGN, source address), the DBC's ID stands for both.
        self._j1939_keys = {j1939.message_key(msg.frame_id): msg.frame_id
                            for msg in db.messages if msg.is_extended_frame} if p.j1939 else {}
        self._command_ids: dict[int, int] = {}  # J1939: source address -> command ID
        self._avc = p.j1939 is not None and \
            j1939.message_key(self.command.frame_id)[0] == j1939.avc_pgn(p.j1939.valve)
        #: The gateway's own diagnostics and the emulator's truth, when the DBC has them.
        self.status = opt("GatewayStatus")
        self.estimate = opt("ParameterEstimate")
        self.truth = opt("PlantTruth")
        self._status_max = {} if self.status is None else {
            n: self.status.get_signal_by_name(n).maximum
            for n in ("SafeStateEntries", "DeadlineMisses", "ComputeTimeMax")}
        #: The optional StopRequest message (None when the DBC has none).
        self.stop_request = opt("StopRequest")
        self.sync = opt(p.sync) if p.sync else None
        self._sync_count = 0
        # (not a message with a signal no codec carries: a profile maps none such)
        self._layouts = {msg.frame_id: FrameLayout(msg) for msg in db.messages
                         if signal_problem(msg) is None}
        #: The DBC's 29-bit IDs (the others are 11-bit ones).
        self.extended_ids = frozenset(msg.frame_id for msg in db.messages
                                      if msg.is_extended_frame)
        try:  # each protected message's data ID (load_dbc checked them already)
            self.e2e = e2e.E2EConfig.from_dbc(db)
        except e2e.E2EConfigError as exc:
            raise ConfigError(str(exc)) from exc
        self._cycles = {msg.frame_id: cycle_time_s(msg) for msg in db.messages
                        if cycle_time_s(msg)}
        #: GatewayStatus in one compiled call (as the valve command): 3 of a 6 us cycle.
        self._status_packed = self._packed(self.status, _STATUS_SIGNALS) if compiled else None
        self._status_values = np.zeros(len(_STATUS_SIGNALS))
        #: ParameterEstimate in one compiled call per multiplexed value (its float32 as
        #: the bits struct packs it to): 4 of a cycle's 6 us where one goes out.
        self._estimate_packed = [self._packed(self.estimate, ("EstimateIndex", f"Estimate_{n}"),
                                              float_bits=True)
                                 for n in PARAMETER_NAMES] if compiled else None
        if self._estimate_packed is not None and (None in self._estimate_packed or any(
                not (s.is_float and s.length == 32) for s in self.estimate.signals
                if s.name.startswith("Estimate_"))):
            self._estimate_packed = None  # (the values are converted to float32's bits)
        self._estimate_values = np.zeros(2)
        for spec in p.messages.values():
            if spec.cycle_ms is not None:
                self._cycles[m(spec.name).frame_id] = spec.cycle_ms / 1000.0
        # A sensor message read in one compiled call, its counter the E2E one: its layout
        # and the slots of its record (sample_layouts).
        self._sensor_packed: dict[int, tuple[PackedSignals, list]] = {}
        self._decoders: dict[int, Callable[[bytes], Decoded]] = {
            self.encoder.frame_id: self._sensor_decoder(
                self.encoder, [inp["angle"], inp.get("velocity")], self._encoder),
            self.pressures.frame_id: self._sensor_decoder(
                self.pressures, [inp["pressure_a"], inp["pressure_b"],
                                 inp.get("pressure_supply")], self._pressures),
        }
        if self.valve_status is not None:
            state = inp.get("valve_state")
            self._following = state.following if state else ValveState.FOLLOWING
            clock = inp.get("valve_lockstep")
            if clock is not None and clock.message != self.valve_status.name:
                self._decoders[m(clock.message).frame_id] = self._plant_clock(m(clock.message),
                                                                              clock)
                clock = None
            self._decoders[self.valve_status.frame_id] = self._sensor_decoder(
                self.valve_status, [inp["spool_position"], state, clock], self._valve_status)
        if p.j1939 is not None and p.j1939.dm1 is not None:
            self._decoders[m(p.j1939.dm1).frame_id] = self._dm1
        if self.truth is not None and self.truth.frame_id not in self._decoders:
            lay = self._layouts[self.truth.frame_id]
            self._dec_truth = lay.decoder("TruthIndex")
            self._dec_truth_value = [lay.decoder(f"True_{n}") for n in PARAMETER_NAMES]
            self._decoders[self.truth.frame_id] = self._truth
        if self.stop_request is not None:
            self._dec_stop = self._layouts[self.stop_request.frame_id].decoder("Reason")
            self._decoders[self.stop_request.frame_id] = self._stop
        if self.sync is not None:
            self._decoders[self.sync.frame_id] = self._on_sync
        #: The setpoint's mapping (``setpoint_angle`` or ``setpoint_velocity``) and its
        #: message, None where the profile maps none.
        self.setpoint_map = next((inp[q] for q in SETPOINTS if q in inp), None)
        self.setpoint = None if self.setpoint_map is None else m(self.setpoint_map.message)
        if self.setpoint is not None:
            self._decoders[self.setpoint.frame_id] = self._setpoint_decoder()
        self._own = {msg.frame_id for msg in (self.command, self.status, self.estimate)
                     if msg is not None}
        self._own_decoders: dict | None = None  # decode_own's, built when first used
        self._cmd = cmd = out["valve_command"]
        sig = self.command.get_signal_by_name(cmd.signal)
        self._cmd_scale = (float(sig.scale), float(sig.offset))
        # The command goes out within the valve's full command (+-command_full_scale_v)
        # and what the signal holds (its bits, the DBC's range, the profile's): raw
        # values low to high (gateway.profile.raw_range); the span's ends for a float.
        full = sorted(cmd.from_si(v) for v in (-p.command_full_scale_v,
                                               p.command_full_scale_v))
        self._cmd_float = sig.is_float
        self._cmd_span = (max(cmd.span[0], full[0]), min(cmd.span[1], full[1]))
        lo, hi = (0, 0) if sig.is_float else cmd.raw or raw_range(sig)
        inner = (0, 0) if sig.is_float else raw_range(sig, *full)
        self._cmd_raw = (max(lo, inner[0]), min(hi, inner[1]))
        if self._avc:  # a port flow (0..100 %) and a direction: the magnitude's range
            self._cmd_raw = (-self._cmd_raw[1], self._cmd_raw[1])
        self._cmd_mode = out["mode"].signal if "mode" in out else None
        self._mode_values = out["mode"].values if "mode" in out else (0, 1, 2)
        self._cmd_source = out["source_counter"].signal if "source_counter" in out else None
        #: Whether the valve command names the sample it answers (a SourceCounter): a
        #: lockstep plant can then tell a command for another sample (CiA 408's RPDO and
        #: J1939's AVC name none: they answer the latest).
        self.command_names_sample = self._cmd_source is not None
        self._cmd_counter = self._counter_signal(self.command)
        self._cmd_count, self._cmd_modulus = 0, 16  # a counter signal of its own width
        if self._cmd_counter and self._cmd_counter != e2e.counter_signal(self.command.name):
            self._cmd_modulus = 1 << self.command.get_signal_by_name(self._cmd_counter).length
        # The command in one compiled call (not J1939's AVC: a flow and a direction).
        self._cmd_e2e = self._cmd_counter == e2e.counter_signal(self.command.name)
        names = [n for n in (cmd.signal, self._cmd_mode, self._cmd_source, self._cmd_counter)
                 if n]
        self._cmd_packed = None if self._avc or not compiled or len(set(names)) < len(names) \
            else self._layouts[self.command.frame_id].packed(
            tuple(names), self.e2e.data_id(self.command.frame_id) if self._cmd_e2e else -1)
        self._cmd_values = np.zeros(len(names))

    def _counter_signal(self, msg) -> str | None:
        spec = self.profile.messages.get(msg.name)
        if spec is None or spec.integrity == "none":
            return None
        return e2e.counter_signal(msg.name) if spec.integrity == "e2e" else spec.counter_signal

    def _sensor_decoder(self, msg, maps: list, build: Callable) -> Callable[[bytes], Decoded]:
        """A decoder of ``msg`` (length and integrity checked) to the SI values of
        ``maps`` (None where a quantity is not mapped): ``build(slots)`` makes the
        function of the counter and the decoded signals that makes the record."""
        fid, integrity = msg.frame_id, self.profile.integrity(msg.name)
        mapped = [sm for sm in maps if sm is not None]
        valid = next((sm.valid for sm in mapped if sm.valid), None)
        counter = self._counter_signal(msg) if integrity == "counter" else None
        names = (*(sm.signal for sm in mapped), *([valid] if valid else []),
                 *([counter] if counter else []))
        decode = self._layouts[fid].decoder(*names)
        build = build(self._slots(maps, valid))
        length, e2e = msg.length, integrity == "e2e"
        # With a SYNC, the two sample messages are numbered by it (devices with counters
        # of their own cannot be paired by those); an alive counter then only shows a
        # device repeating itself.
        by_sync = self.sync is not None and msg.name in (self.encoder.name,
                                                         self.pressures.name)
        own = [0, None]  # frames numbered as received; the last alive counter
        # The length, the CRC and the signals in one compiled call where it applies.
        packed = self._layouts[fid].packed(names, self.e2e.data_id(fid) if e2e else -1) \
            if self.compiled else None
        if packed is not None and e2e and not by_sync:
            self._sensor_packed[fid] = (packed, self._slots(maps, valid))

        def run(data: bytes) -> Decoded:
            if packed is not None:
                status, raw = packed.read(data)
            else:
                status = READ_LENGTH if len(data) != length else \
                    READ_CRC if e2e and not self.e2e.ok(fid, data) else READ_OK
            if status == READ_LENGTH:
                raise LengthError(f"frame 0x{fid:03X} has {len(data)} bytes, expected {length}")
            if status == READ_CRC:
                raise CrcError(f"frame 0x{fid:03X} fails its E2E CRC")
            if packed is None:
                raw = decode(data)
            if e2e:
                c = data[1] & COUNTER_MASK
            elif counter is not None:
                c = int(raw[-1])
                if by_sync:
                    if c == own[1]:
                        raise CounterError(f"frame 0x{fid:03X} repeats alive counter {c}")
                    own[1], c = c, self._sync_count
                c &= 0x0F
            elif by_sync:
                c = self._sync_count
            else:  # the valve's status without a counter: numbered as received
                c = own[0] = (own[0] + 1) & COUNTER_MASK
            return build(c, raw)

        return run

    def _setpoint_decoder(self) -> Callable[[bytes], SetpointFrame]:
        """The setpoint's decoder: its length and integrity checked; a frame that
        repeats its counter is not news (:class:`CounterError`), a value that is not a
        number is refused."""
        msg, sm = self.setpoint, self.setpoint_map
        fid, integrity = msg.frame_id, self.profile.integrity(msg.name)
        counter = self._counter_signal(msg)
        decode = self._layouts[fid].decoder(sm.signal, *([counter] if counter else []))
        last: list[int | None] = [None]

        def run(data: bytes) -> SetpointFrame:
            self._checked(fid, data, msg.length, integrity == "e2e")
            raw = decode(data)
            c = None if counter is None else int(raw[1])
            if c is not None and c == last[0]:
                raise CounterError(f"setpoint frame 0x{fid:03X} repeats its counter {c}")
            value = sm.to_si(raw[0])
            if not math.isfinite(value):
                raise FrameError(f"setpoint frame 0x{fid:03X} carries {value}")
            last[0] = c
            return SetpointFrame(c, value)

        return run

    def setpoint_input(self) -> SignalMap:
        """The setpoint the profile maps (an angle or a velocity demand);
        :class:`ConfigError` naming the profile where it maps none."""
        if self.setpoint_map is None:
            raise ConfigError(f"{self.profile.source} maps no setpoint (an [inputs] "
                              "setpoint_angle or setpoint_velocity)")
        return self.setpoint_map

    def encode_setpoint(self, counter: int, value: float) -> bytes:
        """The setpoint message carrying ``value`` (rad or rad/s, as the profile maps it),
        within the signal's DBC range, with its integrity (``gateway setpoint``, for an
        operator's panel or a planner)."""
        sm = self.setpoint_input()
        msg = self.setpoint
        sig = msg.get_signal_by_name(sm.signal)
        x = sm.from_si(value)
        lo = -math.inf if sig.minimum is None else sig.minimum
        hi = math.inf if sig.maximum is None else sig.maximum
        values = {sm.signal: min(max(x, lo), hi)}
        integrity, name = self.profile.integrity(msg.name), self._counter_signal(msg)
        if integrity == "e2e":
            return self._build(msg, counter, values)
        if name is not None:
            values[name] = counter % (1 << msg.get_signal_by_name(name).length)
        return bytes(self._layouts[msg.frame_id].encode(values))

    def _plant_clock(self, msg, clock) -> Callable[[bytes], PlantClockFrame]:
        fid, decode = msg.frame_id, self._layouts[msg.frame_id].decoder(clock.signal)

        def run(data: bytes) -> PlantClockFrame:
            if len(data) != msg.length:
                raise LengthError(f"frame 0x{fid:X} has {len(data)} bytes, expected {msg.length}")
            return PlantClockFrame(bool(round(decode(data)[0])))

        return run

    def _dm1(self, data: bytes) -> DiagnosticFrame:
        try:
            dm1 = j1939.decode_dm1(data)
        except ValueError as exc:
            raise LengthError(f"DM1: {exc}") from None
        return DiagnosticFrame(tuple((d.spn, d.fmi, d.occurrences) for d in dm1.dtcs))

    def _packed(self, msg, names: tuple[str, ...],
                float_bits: bool = False) -> PackedSignals | None:
        """One of the gateway's own E2E-protected messages in one compiled call (with
        ``float_bits``, its 32-bit floats as their bits), or None where the DBC has not
        the message or the signals, or the compiled writer does not take them."""
        if msg is None or not set(names) <= {s.name for s in msg.signals}:
            return None
        return self._layouts[msg.frame_id].packed(names, self.e2e.data_id(msg.frame_id),
                                                  float_bits)

    def sample_layouts(self) -> tuple[tuple[PackedSignals, list], tuple[PackedSignals, list]] | None:
        """The Encoder's and the Pressures' compiled layouts and record slots, for reading
        a sample's two frames in one compiled call (:func:`gateway.kernel.pair_step`);
        None where one of them is not read so: no E2E protection, a SYNC numbering the
        samples, a layout the compiled reader does not take, J1939 (IDs by address)."""
        if self.j1939 is not None:
            return None
        e, p = (self._sensor_packed.get(m.frame_id) for m in (self.encoder, self.pressures))
        return None if e is None or p is None else (e, p)

    def canonical_id(self, frame_id: int, is_extended: bool) -> int | None:
        """The DBC's ID of a received frame, None for none: the ID itself where the DBC
        declares its message with that frame format (11-bit or 29-bit: a 29-bit frame
        under an 11-bit message's ID is not that message, nor the other way round); on
        a J1939 bus the ID of the DBC message of the same PGN and source address (any
        priority or destination)."""
        if self.j1939 is not None:
            return self._j1939_keys.get(j1939.message_key(frame_id)) if is_extended else None
        return frame_id if (frame_id in self.extended_ids) == is_extended else None

    def is_extended(self, frame_id: int) -> bool:
        """Whether a frame the gateway sends under ``frame_id`` has a 29-bit ID: as the
        DBC declares its message (J1939: always)."""
        return frame_id in self.extended_ids or frame_id > 0x7FF

    def command_id(self, source_address: int | None = None) -> int:
        """The valve command's CAN ID; on J1939 from ``source_address`` (the gateway's
        claimed address), with the DBC's priority."""
        fid = self.command.frame_id
        if self.j1939 is None or source_address is None:
            return fid
        cached = self._command_ids.get(source_address)
        if cached is None:  # once per address, not once per cycle
            i = j1939.parse_id(fid)
            cached = self._command_ids[source_address] = j1939.frame_id(
                i.pgn, source_address, i.destination_address, i.priority)
        return cached

    def integrity(self) -> dict[str, tuple[str, str | None]]:
        """Message name -> (its integrity check, its counter signal) for every message
        the profile maps."""
        return {name: (spec.integrity, spec.counter_signal)
                for name, spec in self.profile.messages.items()}

    def cycle_s(self, frame_id: int) -> float:
        """The cycle time of a message, in seconds: the profile's, else the DBC's
        GenMsgCycleTime."""
        return self._cycles[frame_id]

    def has_cycle(self, frame_id: int) -> bool:
        """Whether the message is cyclic (the DBC or the profile gives its cycle time)."""
        return frame_id in self._cycles

    @property
    def received_ids(self) -> frozenset[int]:
        """The IDs of the frames the gateway reads (sensors, valve status, truth, stop
        request, SYNC): what its receive filters pass."""
        return frozenset(self._decoders)

    def is_own(self, frame_id: int) -> bool:
        """Frames this gateway sends itself (echoes on the bus are not foreign)."""
        return frame_id in self._own

    def decode(self, frame_id: int, data: bytes) -> Decoded | None:
        """Check and decode a received frame (a SYNC frame gives None).

        Raises
        ------
        UnknownFrameError, LengthError, CrcError, FrameError
        """
        fn = self._decoders.get(frame_id)
        if fn is None:
            raise UnknownFrameError(f"frame 0x{frame_id:03X} is not one the gateway reads")
        return fn(data)

    @staticmethod
    def _slots(maps: list, valid: str | None) -> list[tuple[int | None, float, float]]:
        """For each map: (its index among the decoded signals or None, gain, bias); last,
        (the index of the validity flag or None, 1, 0)."""
        out, j = [], 0
        for sm in maps:
            out.append((None, 0.0, 0.0) if sm is None else (j, sm.gain, sm.bias))
            j += sm is not None
        return out + [(j if valid else None, 1.0, 0.0)]

    @staticmethod
    def _encoder(slots: list) -> Callable[[int, list], EncoderFrame]:
        (_, ga, ba), (iv, gv, bv), (iok, _, _) = slots

        def build(c: int, r: list) -> EncoderFrame:
            vel = None if iv is None or (iok is not None and not r[iok]) else gv * r[iv] + bv
            return EncoderFrame(c, ga * r[0] + ba, vel)

        return build

    @staticmethod
    def _pressures(slots: list) -> Callable[[int, list], PressureFrame]:
        (_, ga, ba), (_, gb, bb), (js, gs, bs), _ = slots

        def build(c: int, r: list) -> PressureFrame:
            return PressureFrame(c, ga * r[0] + ba, gb * r[1] + bb,
                                 None if js is None else gs * r[js] + bs)

        return build

    def _valve_status(self, slots: list) -> Callable[[int, list], ValveStatusFrame]:
        (_, g, b), (jst, _, _), (jl, _, _), _ = slots
        following = self._following

        def build(c: int, r: list) -> ValveStatusFrame:
            if jst is None or round(r[jst]) in following:
                state = ValveState.FOLLOWING
            else:
                state = ValveState.NULL if round(r[jst]) == ValveState.NULL else ValveState.FAULT
            return ValveStatusFrame(c, state, jl is not None and bool(r[jl]), g * r[0] + b)

        return build

    def _on_sync(self, data: bytes) -> None:
        """A SYNC: the next sample. Its counter byte (CiA 301) numbers it when present."""
        self._sync_count = (data[0] if data else self._sync_count + 1) & COUNTER_MASK
        return None

    def _checked(self, frame_id: int, data: bytes, length: int = 8, e2e: bool = True) -> None:
        """A frame's length, and with ``e2e`` its CRC: :class:`LengthError`,
        :class:`CrcError`."""
        if len(data) != length:
            raise LengthError(f"frame 0x{frame_id:03X} has {len(data)} bytes, expected "
                              f"{length}")
        if e2e and not self.e2e.ok(frame_id, data):
            raise CrcError(f"frame 0x{frame_id:03X} fails its E2E CRC")

    def _stop(self, data: bytes) -> StopRequestFrame:
        self._checked(self.stop_request.frame_id, data)
        return StopRequestFrame(data[1] & COUNTER_MASK, int(self._dec_stop(data)[0]))

    def _truth(self, data: bytes) -> TruthFrame:
        self._checked(self.truth.frame_id, data)
        index = int(self._dec_truth(data)[0])
        if not 0 <= index < len(PARAMETER_NAMES):
            raise FrameError(f"PlantTruth index {index} out of range")
        return TruthFrame(data[1] & COUNTER_MASK, index, self._dec_truth_value[index](data)[0])

    def decode_own(self, frame_id: int, data: bytes) -> OwnDecoded:
        """Check and decode a frame the gateway sends (:meth:`is_own`), as a listener
        beside it (``gateway monitor``) reads them; the same checks as :meth:`decode`.

        Raises
        ------
        UnknownFrameError, LengthError, CrcError, FrameError
        """
        if self._own_decoders is None:
            self._own_decoders = self._make_own_decoders()
        fn = self._own_decoders.get(frame_id)
        if fn is None:
            raise UnknownFrameError(f"frame 0x{frame_id:03X} is not one the gateway sends")
        return fn(data)

    def _make_own_decoders(self) -> dict[int, Callable[[bytes], OwnDecoded]]:
        out: dict[int, Callable[[bytes], OwnDecoded]] = {}
        if self.status is not None:
            fid = self.status.frame_id
            dec = self._layouts[fid].decoder("GatewayMode", "FaultFlags", "SafeStateEntries",
                                             "DeadlineMisses", "ComputeTimeMax")

            def status(data: bytes) -> GatewayStatusFrame:
                self._checked(fid, data)
                mode, flags, safe, misses, compute = dec(data)
                return GatewayStatusFrame(data[1] & COUNTER_MASK, int(mode), int(flags), int(safe),
                                          int(misses), compute)

            out[fid] = status
        if self.estimate is not None:
            efid = self.estimate.frame_id
            lay = self._layouts[efid]
            dec_index = lay.decoder("EstimateIndex")
            dec_value = [lay.decoder(f"Estimate_{n}") for n in PARAMETER_NAMES]

            def estimate(data: bytes) -> EstimateFrame:
                self._checked(efid, data)
                index = int(dec_index(data)[0])
                if not 0 <= index < len(PARAMETER_NAMES):
                    raise FrameError(f"ParameterEstimate index {index} out of range")
                return EstimateFrame(data[1] & COUNTER_MASK, index, dec_value[index](data)[0])

            out[efid] = estimate
        msg, cmd = self.command, self._cmd
        cfid, integrity = msg.frame_id, self.profile.integrity(msg.name)
        names = [cmd.signal, *([self._cmd_mode] if self._cmd_mode else []),
                 *([self._cmd_source] if self._cmd_source else [])]
        counter = self._cmd_counter if integrity == "counter" else None
        dec_cmd = self._layouts[cfid].decoder(*names, *([counter] if counter else []))
        modes = {v: i for i, v in enumerate(self._mode_values)}
        has_mode, has_source = self._cmd_mode is not None, self._cmd_source is not None

        full_scale = self.profile.command_full_scale_v

        def avc(data: bytes) -> CommandFrame:
            try:
                a = j1939.decode_avc(data)
            except ValueError as exc:
                raise LengthError(f"AVC: {exc}") from None
            moving = a.state in (j1939.AuxValveState.EXTEND, j1939.AuxValveState.RETRACT)
            return CommandFrame(None, CommandMode.CONTROL if moving else None,
                                a.command_fraction * full_scale, None)

        def command(data: bytes) -> CommandFrame:
            self._checked(cfid, data, msg.length, integrity == "e2e")
            r = dec_cmd(data)
            c = (data[1] & COUNTER_MASK if integrity == "e2e" else
                 int(r[-1]) if counter is not None else None)
            return CommandFrame(c, modes.get(int(r[1])) if has_mode else None,
                                cmd.to_si(r[0]), int(r[1 + has_mode]) if has_source else None)

        out[cfid] = avc if self._avc else command
        return out

    # -- frames the gateway sends ------------------------------------------------------
    def _build(self, msg, counter: int, values: dict) -> bytes:
        values[e2e.counter_signal(msg.name)] = counter & COUNTER_MASK
        return self.e2e.protect(msg.frame_id, self._layouts[msg.frame_id].encode(values), counter)

    def command_as_sent(self, command_v: float) -> float:
        """The command (V) the valve command frame carries for ``command_v``: rounded to
        the signal's resolution as cantools encodes it and saturated to what the signal
        holds (its bits and its range, the DBC's and the profile's: +-10 V on the
        project's bus), never wrapped; not finite: 0 V (neutral). What the valve gets,
        hence what the estimator must learn from."""
        u = command_v if math.isfinite(command_v) else 0.0
        scale, offset = self._cmd_scale
        if self._cmd_float:  # an IEEE float signal: its range, the float's precision
            x = min(max(self._cmd.from_si(u), self._cmd_span[0]), self._cmd_span[1])
            return self._cmd.to_si(_FLOAT32.unpack(_FLOAT32.pack(x))[0]
                                   if self.command.get_signal_by_name(self._cmd.signal).length
                                   == 32 else x)
        lo, hi = self._cmd_raw
        raw = round(min(max((self._cmd.from_si(u) - offset) / scale, lo), hi))
        return self._cmd.to_si(raw * scale + offset)

    def encode_command(self, counter: int, mode: int, command_v: float,
                       source_counter: int) -> bytes:
        """The valve command, carrying :meth:`command_as_sent` of ``command_v``; the
        mode and the sample's counter where the profile maps them. J1939's AVC carries
        the command as port flow and direction (:func:`hydraulic_hil_dbc.j1939.encode_avc`):
        null is neutral (blocked, no flow), as is stop; the fail-safe mode the profile's."""
        if self._avc:
            fraction = self.command_as_sent(command_v) / self.profile.command_full_scale_v
            return j1939.encode_avc(fraction if mode == CommandMode.CONTROL else None,
                                    self.j1939.fail_safe, stop=mode == CommandMode.STOP)
        values = {self._cmd.signal: self._cmd.from_si(self.command_as_sent(command_v))}
        if self._cmd_mode:
            values[self._cmd_mode] = self._mode_values[mode]
        if self._cmd_source:
            values[self._cmd_source] = source_counter & COUNTER_MASK
        if self._cmd_counter:
            if self._cmd_e2e:
                values[self._cmd_counter] = counter & COUNTER_MASK
            else:
                values[self._cmd_counter] = self._cmd_count
                self._cmd_count = (self._cmd_count + 1) % self._cmd_modulus
        if self._cmd_packed is not None:  # the values in the order the packing names them
            v = self._cmd_values
            v[:] = tuple(values.values())
            return self._cmd_packed.write(v, counter)
        if self._cmd_e2e:
            return self._build(self.command, counter, values)
        return bytes(self._layouts[self.command.frame_id].encode(values))

    def encode_status(self, counter: int, mode: int, fault_flags: int, safe_entries: int,
                      deadline_misses: int, compute_time_max_s: float) -> bytes:
        """GatewayStatus; ``deadline_misses`` and ``compute_time_max_s`` over the status
        period (the DBC's comments), each held at its signal's maximum."""
        top = self._status_max
        values = (mode, fault_flags & 0xFFFF, min(safe_entries, top["SafeStateEntries"]),
                  min(deadline_misses, top["DeadlineMisses"]),
                  min(max(compute_time_max_s, 0.0), top["ComputeTimeMax"]))
        if self._status_packed is not None:
            v = self._status_values
            v[0], v[1], v[2], v[3], v[4] = values
            return self._status_packed.write(v, counter & COUNTER_MASK)
        return self._build(self.status, counter, dict(zip(_STATUS_SIGNALS, values)))

    def encode_stop_request(self, counter: int, reason: int) -> bytes:
        """StopRequest, for ``gateway stop`` (an operator's panel sends the same)."""
        if self.stop_request is None:
            raise ConfigError("the DBC has no StopRequest message")
        return self._build(self.stop_request, counter, {"Reason": reason & 0xFF})

    def encode_estimate(self, counter: int, index: int, value: float) -> bytes:
        """ParameterEstimate: estimate ``index`` (:data:`PARAMETER_NAMES`) as float32."""
        if self._estimate_packed is not None:
            v = self._estimate_values
            v[0], v[1] = index, int.from_bytes(_FLOAT32.pack(value), "little")
            return self._estimate_packed[index].write(v, counter & COUNTER_MASK)
        return self._build(self.estimate, counter, {
            "EstimateIndex": index, f"Estimate_{PARAMETER_NAMES[index]}": float(value)})


def open_codec(profile: str | Path | None = None, dbc: str | Path | None = None) -> GatewayCodec:
    """The codec of a device profile (its DBC, or ``dbc``), else the project's profile
    on ``dbc`` (default: the project's DBC): what ``--profile`` and ``--dbc`` mean to
    every command.

    Raises
    ------
    ConfigError
        The profile or the DBC cannot be read or does not check.
    """
    if profile:

        p = load_profile(profile, dbc)
        return GatewayCodec(p.db, p)
    return GatewayCodec(load_dbc(dbc))
