"""The gateway's only place where CAN frames are built and parsed, from the DBC.

Every cyclic frame of ``dbc/hydraulic_hil.dbc`` is E2E-protected after AUTOSAR profile 2:
byte 0 is CRC-8/AUTOSAR (polynomial 0x2F, the CRC of profile 2, computed by the
``fastcrc`` library: 0.1 us against 6 us for crccheck) over bytes 1..7 and a data ID, and the low nibble of byte 1 is an alive counter. The data ID
of counter value ``c`` is ``(frame_id + 16 c) mod 256``, so a frame replayed under another
ID or counter fails its CRC. Decoding is pure: bytes in, a frozen record or a
:class:`FrameError` out; checking counters over time is :mod:`gateway.timing`'s job.
"""

from __future__ import annotations

import math
import os
import struct
from dataclasses import dataclass
from pathlib import Path
from typing import Callable

import cantools
import numpy as np
from fastcrc import crc8

from .config import THETA_NAMES, ConfigError, GatewayError

#: The project's DBC; ``HIL_DBC`` in the environment or ``--dbc`` overrides it.
DEFAULT_DBC = Path(__file__).resolve().parents[1] / "dbc" / "hydraulic_hil.dbc"

COMMAND_NULL, COMMAND_CONTROL, COMMAND_STOP = 0, 1, 2
VALVE_NULL, VALVE_FOLLOWING, VALVE_FAULT = 0, 1, 2

_NEEDED = {
    "ValveCommand": ("E2E_CRC", "E2E_Counter", "Mode", "Command", "SourceCounter"),
    "Encoder": ("E2E_CRC", "E2E_Counter", "VelocityValid", "Angle", "Velocity"),
    "Pressures": ("E2E_CRC", "E2E_Counter", "PressureA", "PressureB", "PressureSupply"),
    "ValveStatus": ("E2E_CRC", "E2E_Counter", "State", "Lockstep", "SpoolPosition",
                    "CommandsMissed", "CommandsInvalid"),
    "GatewayStatus": ("E2E_CRC", "E2E_Counter", "Mode", "FaultFlags", "SafeStateEntries",
                      "DeadlineMisses", "ComputeTimeMax"),
    "ParameterEstimate": ("E2E_CRC", "E2E_Counter", "Index",
                          *(f"Estimate_{n}" for n in THETA_NAMES)),
    "PlantTruth": ("E2E_CRC", "E2E_Counter", "Index", *(f"True_{n}" for n in THETA_NAMES)),
}


class FrameError(GatewayError):
    """A received frame cannot be used; ``kind`` names the counter it is booked under."""

    kind = "malformed"


class UnknownFrameError(FrameError):
    kind = "unknown_id"


class LengthError(FrameError):
    kind = "wrong_dlc"


class CrcError(FrameError):
    kind = "crc"


_BYTES = [bytes((b,)) for b in range(256)]


def e2e_crc(frame_id: int, data: bytes | bytearray) -> int:
    """CRC-8/AUTOSAR (0x2F, the CRC of E2E profile 2) over bytes 1..7 and the data ID."""
    return crc8.autosar(bytes(data[1:8]) + _BYTES[(frame_id + 16 * (data[1] & 0x0F)) & 0xFF])


def data_id(frame_id: int, counter: int) -> int:
    """E2E data ID of ``frame_id`` at alive-counter value ``counter``."""
    return (frame_id + 16 * counter) & 0xFF


def protect(frame_id: int, payload: bytearray, counter: int) -> bytes:
    """Set the alive counter and the CRC of an 8-byte payload, in place; return bytes."""
    payload[1] = (payload[1] & 0xF0) | (counter & 0x0F)
    payload[0] = e2e_crc(frame_id, payload)
    return bytes(payload)


def crc_ok(frame_id: int, data: bytes) -> bool:
    """Whether byte 0 is the E2E CRC of the rest, under the frame's data ID."""
    return e2e_crc(frame_id, data) == data[0]


def _crc8_table(poly: int = 0x2F) -> np.ndarray:
    """The byte-wise table of the CRC-8 register update for ``poly`` (MSB first)."""
    table = np.empty(256, dtype=np.uint8)
    for b in range(256):
        c = b
        for _ in range(8):
            c = ((c << 1) ^ poly) & 0xFF if c & 0x80 else (c << 1) & 0xFF
        table[b] = c
    return table


_CRC8_TABLE = _crc8_table()


def crc_ok_columns(frame_id: int, data: np.ndarray) -> np.ndarray:
    """:func:`crc_ok` for many frames at once: ``data`` is ``(n, 8)`` uint8, one frame a
    row; returns a boolean array (the same CRC-8/AUTOSAR, table-driven in numpy)."""
    crc = np.full(len(data), 0xFF, dtype=np.uint8)
    for i in range(1, 8):
        crc = _CRC8_TABLE[crc ^ data[:, i]]
    ids = ((frame_id + 16 * (data[:, 1].astype(np.int64) & 0x0F)) & 0xFF).astype(np.uint8)
    crc = _CRC8_TABLE[crc ^ ids] ^ 0xFF
    return crc == data[:, 0]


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

    def encode(self, values: dict[str, float]) -> bytearray:
        """The payload carrying ``values`` (physical); signals not named are zero."""
        little = big = 0
        for name, v in values.items():
            shift, mask, n, kind, is_big, scale, offset = self.fields[name]
            if kind == 2:
                raw = int.from_bytes(struct.pack("<f" if n == 32 else "<d", v), "little")
            else:
                raw = round((v - offset) / scale) & mask
            if is_big:
                big |= raw << shift
            else:
                little |= raw << shift
        if big:
            little |= int.from_bytes(big.to_bytes(self.length, "big"), "little")
        return bytearray(little.to_bytes(self.length, "little"))


def load_dbc(path: str | Path | None = None) -> cantools.database.can.Database:
    """Load the DBC in strict mode and check it has every message and signal we use.

    Raises
    ------
    ConfigError
        Naming the file and the missing message or signal.
    """
    path = Path(path or os.environ.get("HIL_DBC") or DEFAULT_DBC)
    try:
        db = cantools.database.load_file(str(path), strict=True)
    except OSError as exc:
        raise ConfigError(f"cannot read DBC {path}: {exc.strerror}") from exc
    except Exception as exc:  # cantools raises several parser errors
        raise ConfigError(f"{path}: invalid DBC: {exc}") from exc
    for name, signals in _NEEDED.items():
        try:
            msg = db.get_message_by_name(name)
        except KeyError:
            raise ConfigError(f"{path}: DBC has no message {name!r}") from None
        have = {s.name for s in msg.signals}
        for sig in signals:
            if sig not in have:
                raise ConfigError(f"{path}: message {name} has no signal {sig!r}")
        if msg.length != 8:
            raise ConfigError(f"{path}: message {name} must be 8 bytes long")
        if not msg.cycle_time:
            raise ConfigError(f"{path}: message {name} has no GenMsgCycleTime")
    return db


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
    pressure_supply_pa: float


@dataclass(frozen=True)
class ValveStatusFrame:
    counter: int
    state: int
    lockstep: bool
    spool_position_v: float
    commands_missed: int
    commands_invalid: int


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


Decoded = EncoderFrame | PressureFrame | ValveStatusFrame | TruthFrame | StopRequestFrame


class GatewayCodec:
    """Decode what the plant sends; encode what the gateway sends (dispatch by CAN ID)."""

    def __init__(self, db: cantools.database.can.Database) -> None:
        self.db = db
        m = db.get_message_by_name
        self.command = m("ValveCommand")
        self.encoder = m("Encoder")
        self.pressures = m("Pressures")
        self.valve_status = m("ValveStatus")
        self.status = m("GatewayStatus")
        self.estimate = m("ParameterEstimate")
        self.truth = m("PlantTruth")
        self._decoders = {
            self.encoder.frame_id: self._encoder,
            self.pressures.frame_id: self._pressures,
            self.valve_status.frame_id: self._valve_status,
            self.truth.frame_id: self._truth,
        }
        self._own = {self.command.frame_id, self.status.frame_id, self.estimate.frame_id}
        self._layouts = {msg.frame_id: FrameLayout(msg) for msg in db.messages}
        lay = self._layouts
        # The alive counter is byte 1's low nibble, where protect() puts it.
        self._dec_encoder = lay[self.encoder.frame_id].decoder("VelocityValid", "Angle",
                                                               "Velocity")
        self._dec_pressures = lay[self.pressures.frame_id].decoder("PressureA", "PressureB",
                                                                   "PressureSupply")
        self._dec_valve_status = lay[self.valve_status.frame_id].decoder(
            "State", "Lockstep", "SpoolPosition", "CommandsMissed", "CommandsInvalid")
        self._dec_truth = lay[self.truth.frame_id].decoder("Index")
        self._dec_truth_value = [lay[self.truth.frame_id].decoder(f"True_{n}")
                                 for n in THETA_NAMES]
        names = {msg.name for msg in db.messages}
        #: The optional StopRequest message (None when the DBC has none).
        self.stop_request = m("StopRequest") if "StopRequest" in names else None
        if self.stop_request is not None:
            self._dec_stop = self._layouts[self.stop_request.frame_id].decoder("Reason")
            self._decoders[self.stop_request.frame_id] = self._stop
        self._cmd_signal = self.command.get_signal_by_name("Command")
        self._cmd_limit = self._cmd_signal.maximum or 10.0
        self._cmd_scale = (float(self._cmd_signal.scale), float(self._cmd_signal.offset))

    def cycle_s(self, frame_id: int) -> float:
        """The DBC cycle time (GenMsgCycleTime) of a message, in seconds."""
        return self.db.get_message_by_frame_id(frame_id).cycle_time / 1000.0

    def is_own(self, frame_id: int) -> bool:
        """Frames this gateway sends itself (echoes on the bus are not foreign)."""
        return frame_id in self._own

    def decode(self, frame_id: int, data: bytes) -> Decoded:
        """Check and decode a received frame.

        Raises
        ------
        UnknownFrameError, LengthError, CrcError, FrameError
        """
        fn = self._decoders.get(frame_id)
        if fn is None:
            raise UnknownFrameError(f"frame 0x{frame_id:03X} is not one the gateway reads")
        if len(data) != 8:
            raise LengthError(f"frame 0x{frame_id:03X} has {len(data)} bytes, expected 8")
        if not crc_ok(frame_id, data):
            raise CrcError(f"frame 0x{frame_id:03X} fails its E2E CRC")
        return fn(data)

    def _encoder(self, data: bytes) -> EncoderFrame:
        valid, angle, vel = self._dec_encoder(data)
        return EncoderFrame(data[1] & 0x0F, angle, vel if valid else None)

    def _pressures(self, data: bytes) -> PressureFrame:
        pa, pb, ps = self._dec_pressures(data)
        return PressureFrame(data[1] & 0x0F, pa, pb, ps)

    def _valve_status(self, data: bytes) -> ValveStatusFrame:
        state, lockstep, spool, missed, invalid = self._dec_valve_status(data)
        return ValveStatusFrame(data[1] & 0x0F, int(state), bool(lockstep), spool,
                                int(missed), int(invalid))

    def _stop(self, data: bytes) -> StopRequestFrame:
        return StopRequestFrame(data[1] & 0x0F, int(self._dec_stop(data)[0]))

    def _truth(self, data: bytes) -> TruthFrame:
        index = int(self._dec_truth(data)[0])
        if not 0 <= index < len(THETA_NAMES):
            raise FrameError(f"PlantTruth index {index} out of range")
        return TruthFrame(data[1] & 0x0F, index, self._dec_truth_value[index](data)[0])

    # -- frames the gateway sends ------------------------------------------------------
    def _build(self, msg, counter: int, values: dict) -> bytes:
        values["E2E_Counter"] = counter & 0x0F
        return protect(msg.frame_id, self._layouts[msg.frame_id].encode(values), counter)

    def command_as_sent(self, command_v: float) -> float:
        """The command (V) a ValveCommand frame carries for ``command_v``: saturated to
        the DBC's range (+-10 V) and rounded to the signal's resolution as cantools
        encodes it; what the valve gets, hence what the estimator must learn from."""
        lim = self._cmd_limit
        u = min(max(command_v, -lim), lim) if math.isfinite(command_v) else 0.0
        scale, offset = self._cmd_scale
        return round((u - offset) / scale) * scale + offset

    def encode_command(self, counter: int, mode: int, command_v: float,
                       source_counter: int) -> bytes:
        """ValveCommand, carrying :meth:`command_as_sent` of ``command_v``."""
        return self._build(self.command, counter, {"Mode": mode,
                                                   "Command": self.command_as_sent(command_v),
                                                   "SourceCounter": source_counter & 0x0F})

    def encode_status(self, counter: int, mode: int, fault_flags: int, safe_entries: int,
                      deadline_misses: int, compute_time_max_s: float) -> bytes:
        return self._build(self.status, counter, {
            "Mode": mode, "FaultFlags": fault_flags & 0xFFFF,
            "SafeStateEntries": min(safe_entries, 255),
            "DeadlineMisses": min(deadline_misses, 65535),
            "ComputeTimeMax": min(max(compute_time_max_s, 0.0), 0.00255)})

    def encode_stop_request(self, counter: int, reason: int) -> bytes:
        """StopRequest, for ``gateway stop`` (an operator's panel sends the same)."""
        if self.stop_request is None:
            raise ConfigError("the DBC has no StopRequest message")
        return self._build(self.stop_request, counter, {"Reason": reason & 0xFF})

    def encode_estimate(self, counter: int, index: int, value: float) -> bytes:
        return self._build(self.estimate, counter, {
            "Index": index, f"Estimate_{THETA_NAMES[index]}": float(value)})
