"""The plant emulator's only place where CAN frames are built and parsed, from the DBC.

The mirror of the gateway's codec: it encodes what a valve and its sensors send
(Encoder, Pressures, ValveStatus, PlantTruth) and decodes the ValveCommand (or, with a
CiA 408 DBC, the valve's TPDO1 and RPDO1; with a J1939 DBC, the machine's J1939
frames). E2E protection is AUTOSAR profile 2 by the rule both processes share
(:mod:`hydraulic_hil_dbc.e2e`): CRC8 (0x2F) in byte 0 over bytes 1..7 and the message's
data-ID list at the alive counter in the low nibble of byte 1.

A DBC whose ``ProtocolType`` attribute is ``"J1939"`` (``dbc/j1939_machine.dbc``) makes
the emulator a J1939 machine (:attr:`PlantCodec.j1939`): the angle sensor's BoomAngle and
the pressure transmitter's BoomPressures (a 4-bit counter each, no CRC), the valve's
AVEF0, DM1 and the emulator's EmulatorClock, all 29-bit; the command is AVC0, matched by
PGN whatever its source address (:func:`hydraulic_hil_dbc.j1939.message_key`). Unused
bits go out as 1, as J1939 has it. No PlantTruth, ValveStatus or GatewayStatus there.
"""

from __future__ import annotations

import math
import os
from dataclasses import dataclass
from pathlib import Path
from typing import Callable

import cantools

from hydraulic_hil_dbc import DBC_DIR, cycle_time_s, read_dbc
from hydraulic_hil_dbc.e2e import COUNTER_MASK
from hydraulic_hil_dbc import e2e
from hydraulic_hil_dbc import j1939
from hydraulic_hil_dbc.values import PARAMETER_NAMES, CommandMode, ValveState

from .params import ConfigError, PlantEmulatorError

DEFAULT_DBC = DBC_DIR / "hydraulic_hil.dbc"
#: A DBC with these messages has a CANopen CiA 408 valve instead of the project's.
CIA408_RPDO, CIA408_TPDO = "RPDO1_Valve", "TPDO1_Valve"
#: CiA 408 control word bits 0-2 (Disabled, Hold, device Mode active) -> command mode.
#: Any other word: DISABLED, a stop.
CONTROL_WORD_MODES = {0b111: CommandMode.CONTROL, 0b011: CommandMode.NULL}
#: The DBC ``ProtocolType`` of a J1939 machine (``dbc/j1939_machine.dbc``).
PROTOCOL_J1939 = "J1939"
#: The messages of a J1939 machine's DBC, by their role in the emulator.
J1939_MESSAGES = {"command": "AVC0", "valve_status": "AVEF0", "dm1": "DM1",
                  "clock": "EmulatorClock", "encoder": "BoomAngle", "pressures": "BoomPressures"}
#: The valve command's full scale (V): a J1939 AVC's 100 % flow.
J1939_FULL_SCALE_V = 10.0
#: The AVEF's and DM1's trouble codes: SPN 1907 (auxiliary valve 0's port flow) with FMI 9
#: (abnormal update rate: commands stopped) or FMI 7 (mechanical system not responding:
#: the spool is stuck).
SPN_VALVE_FLOW, FMI_STUCK, FMI_UPDATE_RATE = 1907, 7, 9


def protocol_type(db: cantools.database.can.Database) -> str:
    """The DBC's ``ProtocolType`` attribute (``""`` where it has none)."""
    attrs = getattr(getattr(db, "dbc", None), "attributes", None) or {}
    attr = attrs.get("ProtocolType")
    return "" if attr is None else str(attr.value)


def station_addresses(db: cantools.database.can.Database) -> dict[str, int]:
    """The DBC's nodes with an ``NmStationAddress`` attribute: name -> J1939 address."""
    out: dict[str, int] = {}
    for node in db.nodes:
        attrs = getattr(getattr(node, "dbc", None), "attributes", None) or {}
        attr = attrs.get("NmStationAddress")
        if attr is not None:
            out[node.name] = int(attr.value)
    return out


class CommandError(PlantEmulatorError):
    """A received valve command cannot be used; ``kind`` names its counter."""

    kind = "malformed"


class CommandLengthError(CommandError):
    kind = "wrong_dlc"


class CommandCrcError(CommandError):
    kind = "crc"


def protect(frame_id: int, data: bytes, counter: int) -> bytes:
    """``data`` with alive counter ``counter`` and the CRC that goes with it, under the
    frame's default data ID (the folded ID, which the project's DBCs keep); a codec uses
    its DBC's (:meth:`PlantCodec.protect`)."""
    return e2e.protect(e2e.folded_data_id(frame_id), bytearray(data), counter)


#: The signals the emulator writes or reads of each E2E-protected message, after its CRC
#: and counter: what a DBC must have for the emulator to build and parse its frames.
_SIGNALS = {
    "Encoder": ("Angle", "VelocityValid", "Velocity"),
    "Pressures": ("PressureA", "PressureB", "PressureSupply"),
    "ValveStatus": ("State", "Lockstep", "SpoolPosition", "CommandsMissed", "CommandsInvalid"),
    "ValveCommand": ("CommandMode", "Command", "SourceCounter"),
    "PlantTruth": ("TruthIndex", *(f"True_{n}" for n in PARAMETER_NAMES)),
}


def load_dbc(path: str | Path | None = None) -> cantools.database.can.Database:
    """Load the DBC strictly; a missing message, or a missing signal of one the emulator
    builds or parses, raises :class:`ConfigError` naming it."""
    path = Path(path or os.environ.get("HIL_DBC") or DEFAULT_DBC)
    db = read_dbc(path, ConfigError)
    if protocol_type(db) == PROTOCOL_J1939:
        return _check_j1939(db, path)
    cia408 = any(m.name == CIA408_RPDO for m in db.messages)
    valve = (CIA408_RPDO, CIA408_TPDO) if cia408 else ("ValveCommand", "ValveStatus")
    for name in (*valve, "Encoder", "Pressures", "PlantTruth", "GatewayStatus"):
        try:
            msg = db.get_message_by_name(name)
        except KeyError:
            raise ConfigError(f"{path}: DBC has no message {name!r}") from None
        signals = _SIGNALS.get(name)
        if signals is None or (cia408 and name in ("ValveCommand", "ValveStatus")):
            continue
        have = {sig.name for sig in msg.signals}
        for sig in (e2e.crc_signal(name), e2e.counter_signal(name), *signals):
            if sig not in have:
                raise ConfigError(f"{path}: message {name} has no signal {sig!r}")
    return db


def _check_j1939(db: cantools.database.can.Database,
                 path: Path) -> cantools.database.can.Database:
    """A J1939 machine's DBC: its messages present, extended, each sent from its sender
    node's ``NmStationAddress``."""
    addresses = station_addresses(db)
    for name in J1939_MESSAGES.values():
        try:
            msg = db.get_message_by_name(name)
        except KeyError:
            raise ConfigError(f"{path}: J1939 DBC has no message {name!r}") from None
        if not msg.is_extended_frame:
            raise ConfigError(f"{path}: J1939 message {name} has an 11-bit ID")
        sender = msg.senders[0] if msg.senders else ""
        if sender not in addresses:
            raise ConfigError(f"{path}: J1939 message {name}'s sender {sender!r} has no "
                              "NmStationAddress")
        sa = j1939.parse_id(msg.frame_id).source_address
        if sa != addresses[sender]:
            raise ConfigError(f"{path}: J1939 message {name} is sent from 0x{sa:02X}, but "
                              f"its sender {sender} has address 0x{addresses[sender]:02X}")
    return db


@dataclass(frozen=True)
class ValveCommandFrame:
    counter: int
    mode: int
    command_v: float
    source_counter: int
    #: J1939 AVC only: the fail-safe mode it asks for (:class:`j1939.FailSafeMode`).
    fail_safe: int | None = None


class PlantCodec:
    """Encode the plant's frames, decode valve commands.

    With a CiA 408 DBC (``dbc/cia408_valve.dbc``) the valve's frames are its PDOs: the
    command is RPDO1 (control word, spool setpoint), the status TPDO1 (status word,
    actual spool position), 16384 = 100 % = 10 V; :attr:`cia408` says which.
    """

    def __init__(self, db: cantools.database.can.Database) -> None:
        m = db.get_message_by_name
        self.db = db
        # Per frame ID, per signal: a value held to what the signal carries (_hold).
        self._holds: dict[int, dict[str, Callable[[float], float]]] = {}
        #: A J1939 machine (``ProtocolType`` "J1939"): 29-bit frames, address claims.
        self.j1939 = protocol_type(db) == PROTOCOL_J1939
        #: J1939: the DBC's nodes' addresses (name -> SA); empty otherwise.
        self.addresses: dict[str, int] = {}
        self.dm1 = self.clock_message = None
        if self.j1939:
            self._init_j1939(db)
            return
        self.cia408 = any(msg.name == CIA408_RPDO for msg in db.messages)
        self.command = m(CIA408_RPDO if self.cia408 else "ValveCommand")
        self.encoder = m("Encoder")
        self.pressures = m("Pressures")
        self.valve_status = m(CIA408_TPDO if self.cia408 else "ValveStatus")
        self.truth = m("PlantTruth")
        self.gateway_status_id = m("GatewayStatus").frame_id
        try:
            self.e2e = e2e.E2EConfig.from_dbc(db)
        except e2e.E2EConfigError as exc:
            raise ConfigError(str(exc)) from exc
        self._p_max = self.pressures.get_signal_by_name("PressureA").maximum
        self._angle_lim = self.encoder.get_signal_by_name("Angle").maximum

    def _init_j1939(self, db: cantools.database.can.Database) -> None:
        m = db.get_message_by_name
        self.cia408 = False
        self.command = m(J1939_MESSAGES["command"])
        self.encoder = m(J1939_MESSAGES["encoder"])
        self.pressures = m(J1939_MESSAGES["pressures"])
        self.valve_status = m(J1939_MESSAGES["valve_status"])
        self.dm1 = m(J1939_MESSAGES["dm1"])
        self.clock_message = m(J1939_MESSAGES["clock"])
        self.truth = None
        self.gateway_status_id = None
        self.e2e = None
        self.addresses = station_addresses(db)
        #: The AVC's PGN: a command is matched by it, from any source address.
        self.avc_pgn = j1939.message_key(self.command.frame_id)[0]
        # Per frame ID: the bits no signal uses, sent as 1 (J1939), as a mask.
        self._unused: dict[int, int] = {}
        for msg in (self.encoder, self.pressures, self.valve_status, self.dm1,
                    self.clock_message):
            ones = {s.name: -1 if s.is_signed else (1 << s.length) - 1 for s in msg.signals}
            used = int.from_bytes(msg.encode(ones, scaling=False, strict=False), "little")
            self._unused[msg.frame_id] = ~used & ((1 << (8 * msg.length)) - 1)
        # Per frame ID: the 4-bit counter's first bit (little-endian signals).
        self._counter_bit: dict[int, int] = {}
        for msg in (self.encoder, self.pressures):
            sig = msg.get_signal_by_name(f"{msg.name}_Counter")
            if sig.byte_order != "little_endian" or sig.length != 4:
                raise ConfigError(f"J1939 message {msg.name}: its counter must be a 4-bit "
                                  "little-endian signal")
            self._counter_bit[msg.frame_id] = sig.start
        ang = self.encoder.get_signal_by_name
        self._angle_lim = min(-ang("JointAngle").minimum, ang("JointAngle").maximum)
        self._vel_lim = min(-ang("JointVelocity").minimum, ang("JointVelocity").maximum)
        self._p_max_kpa = self.pressures.get_signal_by_name("CylinderPressureA").maximum

    @property
    def extended(self) -> bool:
        """Whether the emulator's frames have 29-bit IDs (a J1939 DBC)."""
        return self.j1939

    def is_extended(self, frame_id: int) -> bool:
        """Whether the frame of ``frame_id`` has a 29-bit ID."""
        return self.j1939

    @property
    def names_sample(self) -> bool:
        """Whether a valve command names the sample it answers (the project's
        SourceCounter); a CiA 408 RPDO or a J1939 AVC answers the latest."""
        return not (self.cia408 or self.j1939)

    def fault_targets(self) -> dict[str, int]:
        """The frames faults may target, by their role's name in the project's DBC."""
        roles = {"Encoder": self.encoder, "Pressures": self.pressures,
                 "ValveStatus": self.valve_status, "PlantTruth": self.truth}
        return {role: msg.frame_id for role, msg in roles.items() if msg is not None}

    def sync_frame(self, k: int) -> tuple[int, bytes] | None:
        """The SYNC before sample ``k``: none on the project's buses."""
        return None

    @property
    def sample_cycle_s(self) -> float:
        """The period of the sensor sample (the Encoder's, or the J1939 BoomAngle's)."""
        return cycle_time_s(self.encoder)

    def cycle_s(self, name: str) -> float:
        return cycle_time_s(self.db.get_message_by_name(name))

    @property
    def status_cycle_s(self) -> float:
        """The valve status frame's cycle (ValveStatus, or the CiA 408 TPDO1's)."""
        return cycle_time_s(self.valve_status)

    def protect(self, frame_id: int, data: bytes, counter: int) -> bytes:
        """``data`` with alive counter ``counter`` and its CRC under the DBC's data ID (a
        J1939 frame: its counter signal set, no CRC; a frame without one as it was)."""
        if self.j1939:
            bit = self._counter_bit.get(frame_id)
            if bit is None:
                return bytes(data)
            v = int.from_bytes(bytes(data), "little") & ~(COUNTER_MASK << bit) | (counter & COUNTER_MASK) << bit
            return v.to_bytes(len(data), "little")
        return self.e2e.protect(frame_id, bytearray(data), counter)

    def counter_of(self, frame_id: int, data: bytes) -> int:
        """The alive counter of a frame the emulator built (0..15): the E2E nibble of
        byte 1, or a J1939 frame's counter signal (0 for a frame without one)."""
        if not self.j1939:
            return data[1] & COUNTER_MASK
        bit = self._counter_bit.get(frame_id)
        return 0 if bit is None else (int.from_bytes(bytes(data), "little") >> bit) & COUNTER_MASK

    def _held(self, msg, values: dict[str, float]) -> dict[str, float]:
        """``values`` held to what their signals carry (a narrow signal of a user's DBC:
        never wrapped, never refused by cantools mid-run)."""
        holds = self._holds.get(msg.frame_id)
        if holds is None:
            holds = self._holds[msg.frame_id] = {s.name: _hold(s) for s in msg.signals}
        return {name: holds[name](v) for name, v in values.items()}

    def _build(self, msg, counter: int, values: dict) -> bytes:
        values[e2e.crc_signal(msg.name)] = 0
        values[e2e.counter_signal(msg.name)] = counter & COUNTER_MASK
        return self.protect(msg.frame_id, msg.encode(self._held(msg, values), scaling=True,
                                                     strict=False), counter)

    def encode_encoder(self, counter: int, angle_rad: float, velocity_rad_s: float | None) -> bytes:
        """The Encoder frame (a J1939 DBC: BoomAngle, :meth:`encode_boom_angle`)."""
        if self.j1939:
            return self.encode_boom_angle(counter, angle_rad, velocity_rad_s)
        lim = self._angle_lim
        return self._build(self.encoder, counter, {
            "Angle": min(max(angle_rad, -lim), lim),
            "VelocityValid": 0 if velocity_rad_s is None else 1,
            "Velocity": 0.0 if velocity_rad_s is None else min(max(velocity_rad_s, -lim), lim)})

    def encode_pressures(self, counter: int, p1_pa: float, p2_pa: float, ps_pa: float) -> bytes:
        """The Pressures frame (a J1939 DBC: BoomPressures, :meth:`encode_boom_pressures`)."""
        if self.j1939:
            return self.encode_boom_pressures(counter, p1_pa, p2_pa, ps_pa)
        hi = self._p_max
        return self._build(self.pressures, counter, {
            "PressureA": min(max(p1_pa, 0.0), hi), "PressureB": min(max(p2_pa, 0.0), hi),
            "PressureSupply": min(max(ps_pa, 0.0), hi)})

    def encode_valve_status(self, counter: int, state: int, lockstep: bool, spool_v: float,
                            missed: int, invalid: int) -> bytes:
        return self._build(self.valve_status, counter, {
            "State": state, "Lockstep": int(lockstep),
            "SpoolPosition": min(max(spool_v, -10.0), 10.0),
            "CommandsMissed": min(missed, 65535), "CommandsInvalid": min(invalid, 65535)})

    def encode_valve_tpdo(self, status_rmhd: int, lockstep: bool, spool_v: float) -> bytes:
        """CiA 408 TPDO1: status word bits 0-3 and the emulator's bit 14, actual spool
        position in % (10 V = 100 %)."""
        return self.valve_status.encode({
            "StatusRMHD": status_rmhd, "StatusLocal": 0, "StatusLockstep": int(lockstep),
            "SplActualValue": min(max(10.0 * spool_v, -100.0), 100.0)}, strict=False)

    # -- J1939 --------------------------------------------------------------------------
    def _j1939_build(self, msg, values: dict[str, float]) -> bytes:
        """``msg`` encoded with its unused bits set to 1."""
        data = msg.encode(self._held(msg, values), scaling=True, strict=False)
        v = int.from_bytes(data, "little") | self._unused[msg.frame_id]
        return v.to_bytes(len(data), "little")

    def encode_boom_angle(self, counter: int, angle_rad: float,
                          velocity_rad_s: float | None) -> bytes:
        """J1939 BoomAngle (PGN 0xFF40, the angle sensor's).

        Parameters
        ----------
        counter : int
            The sample's index; its low 4 bits are sent (``BoomAngle_Counter``).
        angle_rad : float
            Joint angle (rad), clamped to the signal's range.
        velocity_rad_s : float or None
            Joint rate (rad/s), clamped to the signal's range; None: angle only
            (``JointVelocityValid`` 0, rate 0).
        """
        a, w = self._angle_lim, self._vel_lim
        return self._j1939_build(self.encoder, {
            "JointAngle": min(max(angle_rad, -a), a),
            "JointVelocity": 0.0 if velocity_rad_s is None else min(max(velocity_rad_s, -w), w),
            "JointVelocityValid": 0 if velocity_rad_s is None else 1,
            "BoomAngle_Counter": counter & COUNTER_MASK})

    def encode_boom_pressures(self, counter: int, p1_pa: float, p2_pa: float,
                              ps_pa: float) -> bytes:
        """J1939 BoomPressures (PGN 0xFF41, the pressure transmitter's).

        Parameters
        ----------
        counter : int
            The sample's index; its low 4 bits are sent (``BoomPressures_Counter``).
        p1_pa, p2_pa, ps_pa : float
            Piston-side, rod-side and supply pressures (Pa absolute); sent in kPa
            (1 kPa/bit), clamped to 0..64255 kPa.
        """
        hi = self._p_max_kpa

        def kpa(p_pa: float) -> float:
            return min(max(p_pa / 1000.0, 0.0), hi)

        return self._j1939_build(self.pressures, {
            "CylinderPressureA": kpa(p1_pa), "CylinderPressureB": kpa(p2_pa),
            "SupplyPressure": kpa(ps_pa), "BoomPressures_Counter": counter & COUNTER_MASK})

    def encode_avef(self, spool_v: float, state: j1939.AuxValveState | None = None,
                    fail_safe: j1939.FailSafeMode = j1939.FailSafeMode.BLOCK) -> bytes:
        """J1939 AVEF0 (auxiliary valve 0's estimated flow) from the spool.

        Parameters
        ----------
        spool_v : float
            Spool position (V); the signed flow fraction is ``spool_v / 10 V``.
        state : AuxValveState, optional
            By default from the flow's sign; BLOCKED (fail-safe) or ERROR send flows of 0.
        fail_safe : FailSafeMode
            The fail-safe mode the valve holds.
        """
        return j1939.encode_avef(spool_v / J1939_FULL_SCALE_V, fail_safe, state=state)

    def encode_dm1(self, dtcs: tuple[j1939.Dtc, ...] = ()) -> bytes:
        """J1939 DM1 (single frame): the amber warning lamp on while a trouble code is
        active. Only the first of several DTCs is sent: more need the transport protocol
        (BAM), which neither the DBC nor this emulator has."""
        amber = j1939.Lamp.ON if dtcs else j1939.Lamp.OFF
        return j1939.encode_dm1(j1939.Lamps(amber_warning=amber), tuple(dtcs[:1]))

    def encode_emulator_clock(self, lockstep: bool) -> bytes:
        """J1939 EmulatorClock (proprietary B 0xFF30): the emulator's lockstep flag."""
        return self._j1939_build(self.clock_message, {"EmulatorLockstep": int(lockstep)})

    def encode_address_claim(self, name: j1939.Name, address: int) -> tuple[int, bytes]:
        """An Address Claimed (PGN 60928, to global) of ``name`` from ``address``:
        ``(29-bit frame ID, data)``."""
        frame = j1939.address_claimed(name, address)
        return frame.frame_id, frame.data

    def encode_truth(self, counter: int, index: int, value: float) -> bytes:
        return self._build(self.truth, counter, {"TruthIndex": index,
                                                 f"True_{PARAMETER_NAMES[index]}": float(value)})

    def decode_command(self, data: bytes) -> ValveCommandFrame:
        """Check and decode a ValveCommand.

        Raises
        ------
        CommandLengthError, CommandCrcError, CommandError
        """
        if self.cia408:
            return self._decode_rpdo(data)
        if self.j1939:
            return self._decode_avc(data)
        fid = self.command.frame_id
        if len(data) != 8:
            raise CommandLengthError(f"valve command has {len(data)} bytes, expected 8")
        if not self.e2e.ok(fid, data):
            raise CommandCrcError("valve command fails its E2E CRC")
        s = self.command.decode(data, decode_choices=False)
        u = s["Command"]
        if not math.isfinite(u) or abs(u) > 10.0 + 1e-9:
            raise CommandError(f"valve command {u} V out of range")
        return ValveCommandFrame(s[e2e.counter_signal(self.command.name)], s["CommandMode"], u,
                                 s["SourceCounter"])

    def _decode_rpdo(self, data: bytes) -> ValveCommandFrame:
        """CiA 408 RPDO1 as a command: the control word's mode, the setpoint in volts;
        no counter (``-1``: the sample it answers is the latest one sent)."""
        if len(data) != self.command.length:
            raise CommandLengthError(f"RPDO1 has {len(data)} bytes, expected "
                                     f"{self.command.length}")
        s = self.command.decode(data, decode_choices=False)
        mode = CONTROL_WORD_MODES.get(s["ControlWord"] & 0b111, CommandMode.STOP)
        u = 0.1 * s["SplSetpoint"]
        if not math.isfinite(u) or abs(u) > 10.0 + 1e-9:
            raise CommandError(f"RPDO1 setpoint {u} V out of range")
        return ValveCommandFrame(-1, mode, u, -1)

    def _decode_avc(self, data: bytes) -> ValveCommandFrame:
        """J1939 AVC as a command: extend or retract at the port flow is CONTROL at
        ``command_fraction * 10 V``, blocked (or float, which the emulated valve does
        not do: it blocks) NULL; no counter (``-1``: it answers the latest sample).

        Raises
        ------
        CommandLengthError
            Not 8 bytes.
        CommandError
            Valve state "don't care" or reserved, or extend or retract without a flow.
        """
        if len(data) != 8:
            raise CommandLengthError(f"AVC has {len(data)} bytes, expected 8")
        avc = j1939.decode_avc(data)
        S = j1939.AuxValveState
        if avc.state in (S.EXTEND, S.RETRACT):
            if avc.port_flow_percent is None:
                raise CommandError("AVC commands a flow that is not available")
            mode, u = CommandMode.CONTROL, J1939_FULL_SCALE_V * avc.command_fraction
        elif avc.state in (S.BLOCKED, S.FLOAT):
            mode, u = CommandMode.NULL, 0.0
        else:
            raise CommandError(f"AVC valve state {int(avc.state)} is no command")
        return ValveCommandFrame(-1, mode, u, -1, fail_safe=int(avc.fail_safe))


class ProfileCodec:
    """The emulator's frames as a device profile maps them (:mod:`hydraulic_hil_dbc.profile`):
    a machine's own encoder, pressure transmitters and valve, on its own DBC.

    The mirror of the gateway reading the same profile: each sensor quantity in SI units
    goes out as ``x = (si - bias) / gain`` on its signal (the profile's unit, scale,
    offset and sign; the neutral and range of a valve command), held to what the signal
    can carry, with the message's integrity (the project's E2E CRC and counter, an alive
    counter of the signal's own width, or none); a profile with a SYNC gets one before
    each sample (the CiA 301 counter where the SYNC has a byte for it); the valve command
    is read back through the same mapping. The interface is :class:`PlantCodec`'s for a
    plain bus (no CANopen stack, no J1939 claims).

    Parameters
    ----------
    profile : DeviceProfile
        The machine's profile (``plant-emulator run --profile FILE``).
    """

    j1939 = False
    cia408 = False
    dm1 = clock_message = None

    def __init__(self, profile) -> None:
        self.profile = p = profile
        self.db = db = p.db
        m = db.get_message_by_name
        names = {msg.name for msg in db.messages}
        self.addresses: dict[str, int] = {}
        self.command = m(p.outputs["valve_command"].message)
        self.encoder = m(p.inputs["angle"].message)
        self.pressures = m(p.inputs["pressure_a"].message)
        self.valve_status = m(p.inputs["spool_position"].message) \
            if "spool_position" in p.inputs else None
        self.sync = m(p.sync) if p.sync else None
        self._sync_number = 0  # the last SYNC's number (its CiA 301 counter)
        self._sample_ids = (self.encoder.frame_id, self.pressures.frame_id)
        self.truth = m("PlantTruth") if "PlantTruth" in names else None
        self.gateway_status_id = m("GatewayStatus").frame_id if "GatewayStatus" in names \
            else None
        #: Whether a command names the sample it answers (a mapped source counter); one
        #: that does not answers the latest sample (as a CANopen or J1939 valve).
        self.names_sample = "source_counter" in p.outputs
        try:
            self.e2e = e2e.E2EConfig.from_dbc(db)
        except e2e.E2EConfigError as exc:
            raise ConfigError(str(exc)) from exc
        self._extended = frozenset(msg.frame_id for msg in db.messages if msg.is_extended_frame)
        self._count: dict[int, int] = {}  # per frame ID: frames sent (an alive counter)
        self._counter_sig: dict[int, tuple[str, int] | None] = {}  # name, width
        for msg in (self.encoder, self.pressures, self.valve_status, self.command):
            if msg is None:
                continue
            spec = p.messages.get(msg.name)
            integrity = "none" if spec is None else spec.integrity
            if integrity == "counter":
                sig = msg.get_signal_by_name(spec.counter_signal)
                self._counter_sig[msg.frame_id] = (sig.name, sig.length)
            elif integrity == "e2e":
                self._counter_sig[msg.frame_id] = (e2e.counter_signal(msg.name), 4)
            else:
                self._counter_sig[msg.frame_id] = None
        self._cmd = p.outputs["valve_command"]
        self._mode = p.outputs.get("mode")
        self._source = p.outputs.get("source_counter")
        #: Per sent message, per signal: how a physical value is held to what it carries.
        self._holds = {msg.frame_id: {sig.name: _hold(sig) for sig in msg.signals}
                       for msg in (self.encoder, self.pressures, self.valve_status)
                       if msg is not None}
        state = p.inputs.get("valve_state")
        self._following = state.following[0] if state else ValveState.FOLLOWING
        self._fault_state = next(v for v in range(256) if state is None or (
            v not in state.following and v != ValveState.NULL))

    # -- what the node asks of a codec ------------------------------------------------
    def is_extended(self, frame_id: int) -> bool:
        return frame_id in self._extended

    @property
    def extended(self) -> bool:
        return bool(self._extended)

    def fault_targets(self) -> dict[str, int]:
        """The frames faults may target, by their role's name in the project's DBC."""
        roles = {"Encoder": self.encoder, "Pressures": self.pressures,
                 "ValveStatus": self.valve_status, "PlantTruth": self.truth}
        return {role: msg.frame_id for role, msg in roles.items() if msg is not None}

    def _cycle(self, msg) -> float:
        spec = self.profile.messages.get(msg.name)
        if spec is not None and spec.cycle_ms is not None:
            return spec.cycle_ms / 1000.0
        return cycle_time_s(msg)

    @property
    def sample_cycle_s(self) -> float:
        return self._cycle(self.encoder)

    def cycle_s(self, name: str) -> float:
        return self._cycle(self.db.get_message_by_name(name))

    @property
    def status_cycle_s(self) -> float:
        return self._cycle(self.valve_status) if self.valve_status is not None else \
            self.sample_cycle_s

    def protect(self, frame_id: int, data: bytes, counter: int) -> bytes:
        """``data`` with its alive counter set to ``counter`` (modulo the signal's width)
        and, under E2E, its CRC; a frame without a counter as it was."""
        spec = self._counter_sig.get(frame_id)
        if spec is None:
            return bytes(data)
        if spec[1] == 4 and spec[0] == e2e.counter_signal(self._name(frame_id)):
            return self.e2e.protect(frame_id, bytearray(data), counter)
        msg = self.db.get_message_by_frame_id(frame_id)
        values = msg.decode(bytes(data), decode_choices=False, scaling=False)
        values[spec[0]] = counter % (1 << spec[1])
        return msg.encode(values, scaling=False, strict=False)

    def counter_of(self, frame_id: int, data: bytes) -> int:
        """The frame's sample counter modulo 16 as the gateway numbers it: a sample
        frame's SYNC's where the profile has one (what a source counter echoes), else
        its alive counter (0 for a frame without one)."""
        if self.sync is not None and frame_id in self._sample_ids:
            return self._sync_number & COUNTER_MASK
        spec = self._counter_sig.get(frame_id)
        if spec is None:
            return 0
        msg = self.db.get_message_by_frame_id(frame_id)
        return int(msg.decode(bytes(data), decode_choices=False, scaling=False)[spec[0]]) & COUNTER_MASK

    def _name(self, frame_id: int) -> str:
        return self.db.get_message_by_frame_id(frame_id).name

    # -- frames the devices send ------------------------------------------------------
    def _build(self, msg, values: dict[str, float]) -> bytes:
        """``msg`` with ``values`` (physical, DBC units) held to what each signal can
        carry, unmapped signals 0, and its integrity."""
        fid = msg.frame_id
        holds = self._holds[fid]
        out = {sig.name: holds[sig.name](0.0) for sig in msg.signals}
        for name, x in values.items():
            out[name] = holds[name](x)
        n = self._count[fid] = self._count.get(fid, -1) + 1
        spec = self._counter_sig.get(fid)
        if spec is not None:  # the alive counter in the one encode (E2E: then its CRC)
            out[spec[0]] = n % (1 << spec[1])
        data = msg.encode(out, scaling=True, strict=False)
        if spec is not None and spec[0] == e2e.counter_signal(msg.name):
            return self.e2e.protect(fid, bytearray(data), n)
        return data

    def _put(self, values: dict, quantity: str, si: float | None) -> None:
        sm = self.profile.inputs.get(quantity)
        if sm is not None and si is not None:
            values[sm.signal] = sm.from_si(si)

    def sync_frame(self, k: int) -> tuple[int, bytes] | None:
        """The SYNC before sample ``k`` (None: the profile has none): its CiA 301
        counter (1..240) where the message has a byte for it, else empty."""
        if self.sync is None:
            return None
        self._sync_number = k % 240 + 1 if self.sync.length >= 1 else k + 1
        return self.sync.frame_id, bytes([self._sync_number]) if self.sync.length >= 1 else b""

    def encode_encoder(self, counter: int, angle_rad: float, velocity_rad_s: float | None) -> bytes:
        values: dict[str, float] = {}
        self._put(values, "angle", angle_rad)
        vel = self.profile.inputs.get("velocity")
        if vel is not None:
            self._put(values, "velocity", 0.0 if velocity_rad_s is None else velocity_rad_s)
            if vel.valid:
                values[vel.valid] = 0 if velocity_rad_s is None else 1
        return self._build(self.encoder, values)

    def encode_pressures(self, counter: int, p1_pa: float, p2_pa: float, ps_pa: float) -> bytes:
        values: dict[str, float] = {}
        for q, v in (("pressure_a", p1_pa), ("pressure_b", p2_pa), ("pressure_supply", ps_pa)):
            self._put(values, q, v)
        return self._build(self.pressures, values)

    def encode_valve_status(self, counter: int, state: int, lockstep: bool, spool_v: float,
                            missed: int, invalid: int) -> bytes:
        values: dict[str, float] = {}
        self._put(values, "spool_position", spool_v)
        st = self.profile.inputs.get("valve_state")
        if st is not None:
            values[st.signal] = {ValveState.FOLLOWING: self._following,
                                 ValveState.NULL: ValveState.NULL}.get(state, self._fault_state)
        clock = self.profile.inputs.get("valve_lockstep")
        if clock is not None and clock.message == self.valve_status.name:
            values[clock.signal] = int(lockstep)
        return self._build(self.valve_status, values)

    def encode_truth(self, counter: int, index: int, value: float) -> bytes:
        values = {"TruthIndex": index, f"True_{PARAMETER_NAMES[index]}": float(value),
                  e2e.crc_signal(self.truth.name): 0,
                  e2e.counter_signal(self.truth.name): counter & COUNTER_MASK}
        data = self.truth.encode(values, scaling=True, strict=False)
        return self.e2e.protect(self.truth.frame_id, bytearray(data), counter)

    # -- the valve command ------------------------------------------------------------
    def decode_command(self, data: bytes) -> ValveCommandFrame:
        """The valve command through the profile's mapping: ``(counter, mode, volts,
        source counter)``, -1 for a counter the profile does not map; a mode value that
        is none of the profile's three is a stop.

        Raises
        ------
        CommandLengthError, CommandCrcError, CommandError
        """
        msg = self.command
        if len(data) != msg.length:
            raise CommandLengthError(f"valve command has {len(data)} bytes, expected "
                                     f"{msg.length}")
        spec = self._counter_sig.get(msg.frame_id)
        e2e_protected = spec is not None and spec[0] == e2e.counter_signal(msg.name)
        if e2e_protected and not self.e2e.ok(msg.frame_id, data):
            raise CommandCrcError("valve command fails its E2E CRC")
        s = msg.decode(bytes(data), decode_choices=False)
        u = self._cmd.to_si(s[self._cmd.signal])
        full = self.profile.command_full_scale_v
        if not math.isfinite(u) or abs(u) > full * (1 + 1e-6) + 1e-9:
            raise CommandError(f"valve command {u} V out of range")
        mode = CommandMode.CONTROL
        if self._mode is not None:
            values = self._mode.values  # (null, control, stop)
            raw = round(s[self._mode.signal])
            mode = CommandMode(values.index(raw)) if raw in values else CommandMode.STOP
        counter = int(s[spec[0]]) & COUNTER_MASK if spec is not None else -1
        source = int(s[self._source.signal]) & COUNTER_MASK if self._source is not None else -1
        return ValveCommandFrame(counter, mode, u, source)


def _hold(sig):
    """The function that holds a physical value to what ``sig`` can carry: its DBC
    range and its bits, on its resolution (so that cantools encodes it, never wrapped
    or refused); not a number: the value nearest 0."""
    from hydraulic_hil_dbc.profile import raw_range

    if sig.is_float:
        lo = -math.inf if sig.minimum is None else sig.minimum
        hi = math.inf if sig.maximum is None else sig.maximum
        return lambda x: min(max(x, lo), hi) if not math.isnan(x) else min(max(0.0, lo), hi)
    r_lo, r_hi = raw_range(sig)
    scale, offset = float(sig.scale), float(sig.offset)
    if r_lo > r_hi:  # nothing fits the DBC's range: the bits alone
        n = sig.length
        r_lo, r_hi = (-(1 << (n - 1)), (1 << (n - 1)) - 1) if sig.is_signed else (0, (1 << n) - 1)
    zero = min(max(round(-offset / scale), r_lo), r_hi)

    def held(x: float) -> float:
        r = round(min(max((x - offset) / scale, r_lo), r_hi)) if math.isfinite(x) else zero
        return r * scale + offset

    return held


def plant_codec(dbc: str | None = None, profile: str | None = None):
    """The emulator's codec: a device profile's (:class:`~plant_emulator.codec.ProfileCodec`;
    a CiA 408 or J1939 profile's DBC takes the emulator's own devices), else the DBC's
    (the project's by default).

    Raises
    ------
    ConfigError
        The profile or the DBC cannot be read or does not check.
    """
    if profile:
        from hydraulic_hil_dbc.profile import load_profile

        p = load_profile(profile, dbc, ConfigError)
        if p.canopen is None and p.j1939 is None:
            return ProfileCodec(p)
        dbc = str(p.dbc)
    return PlantCodec(load_dbc(dbc))
