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
from dataclasses import dataclass
from pathlib import Path

import cantools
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


def e2e_crc(frame_id: int, data: bytes | bytearray) -> int:
    """CRC-8/AUTOSAR (0x2F, the CRC of E2E profile 2) over bytes 1..7 and the data ID."""
    return crc8.autosar(bytes(data[1:8]) + bytes((data_id(frame_id, data[1] & 0x0F),)))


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


Decoded = EncoderFrame | PressureFrame | ValveStatusFrame | TruthFrame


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
        self._cmd_limit = self.command.get_signal_by_name("Command").maximum or 10.0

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
        s = self.encoder.decode(data, decode_choices=False)
        vel = s["Velocity"] if s["VelocityValid"] else None
        return EncoderFrame(s["E2E_Counter"], s["Angle"], vel)

    def _pressures(self, data: bytes) -> PressureFrame:
        s = self.pressures.decode(data, decode_choices=False)
        return PressureFrame(s["E2E_Counter"], s["PressureA"], s["PressureB"],
                             s["PressureSupply"])

    def _valve_status(self, data: bytes) -> ValveStatusFrame:
        s = self.valve_status.decode(data, decode_choices=False)
        return ValveStatusFrame(s["E2E_Counter"], s["State"], bool(s["Lockstep"]),
                                s["SpoolPosition"], s["CommandsMissed"], s["CommandsInvalid"])

    def _truth(self, data: bytes) -> TruthFrame:
        s = self.truth.decode(data, decode_choices=False)
        index = s["Index"]
        if not 0 <= index < len(THETA_NAMES):
            raise FrameError(f"PlantTruth index {index} out of range")
        return TruthFrame(s["E2E_Counter"], index, s[f"True_{THETA_NAMES[index]}"])

    # -- frames the gateway sends ------------------------------------------------------
    def _build(self, msg, counter: int, values: dict) -> bytes:
        values["E2E_CRC"] = 0
        values["E2E_Counter"] = counter & 0x0F
        payload = bytearray(msg.encode(values, scaling=True, strict=False))
        return protect(msg.frame_id, payload, counter)

    def encode_command(self, counter: int, mode: int, command_v: float,
                       source_counter: int) -> bytes:
        """ValveCommand; the command is saturated to the DBC's range (+-10 V)."""
        lim = self._cmd_limit
        u = min(max(command_v, -lim), lim) if math.isfinite(command_v) else 0.0
        return self._build(self.command, counter, {"Mode": mode, "Command": u,
                                                   "SourceCounter": source_counter & 0x0F})

    def encode_status(self, counter: int, mode: int, fault_flags: int, safe_entries: int,
                      deadline_misses: int, compute_time_max_s: float) -> bytes:
        return self._build(self.status, counter, {
            "Mode": mode, "FaultFlags": fault_flags & 0xFFFF,
            "SafeStateEntries": min(safe_entries, 255),
            "DeadlineMisses": min(deadline_misses, 65535),
            "ComputeTimeMax": min(max(compute_time_max_s, 0.0), 0.00255)})

    def encode_estimate(self, counter: int, index: int, value: float) -> bytes:
        return self._build(self.estimate, counter, {
            "Index": index, f"Estimate_{THETA_NAMES[index]}": float(value)})
