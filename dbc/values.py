"""The DBC's value tables as enums: one name per meaning, on both sides.

Each enum mirrors a ``VAL_`` table of ``hydraulic_hil.dbc`` (a test checks them against
it, member for entry): the DBC stays the contract, and these are its names in Python.
The gateway and the plant emulator both import them from here, so a mode, a valve state
or a fault bit has one name wherever it is used.

IntFlag arithmetic costs about 2 us an operation in Python 3.11 (an int's takes 25 ns),
so the per-sample path combines plain ints: :data:`FAULT_BITS` holds each flag's value
by the same name.
"""

from __future__ import annotations

from enum import IntEnum, IntFlag
from types import SimpleNamespace


class CommandMode(IntEnum):
    """``ValveCommand.CommandMode``: what the valve is told to do."""

    NULL = 0  # spool to its null position
    CONTROL = 1  # follow the command
    STOP = 2  # the gateway stops: null, and expect nothing more


class ValveState(IntEnum):
    """``ValveStatus.State``: what the valve does."""

    NULL = 0
    FOLLOWING = 1
    FAULT = 2


class GatewayMode(IntEnum):
    """``GatewayStatus.GatewayMode``: the supervisor's mode."""

    INIT = 0
    RUN = 1
    SAFE = 2
    STOPPED = 3


class StopReason(IntEnum):
    """``StopRequest.Reason``."""

    OPERATOR = 0
    EMERGENCY_STOP = 1
    SUPERVISOR = 2


class FaultFlag(IntFlag):
    """``GatewayStatus.FaultFlags``. The :data:`EVENT_FLAGS` report events since the
    last status frame, the others conditions that hold now."""

    ENCODER_STALE = 1 << 0
    PRESSURES_STALE = 1 << 1
    CRC_ERROR = 1 << 2
    COUNTER_ANOMALY = 1 << 3  # a jump, repeat or out-of-order counter
    DEADLINE_MISS = 1 << 4
    VALVE_STATUS_STALE = 1 << 5
    NO_COMPLETE_SAMPLE = 1 << 6  # no Encoder + Pressures pair within the timeout
    SENSOR_IMPLAUSIBLE = 1 << 7  # a reading out of range, jumping or stuck
    SUPPLY_LOW = 1 << 8  # supply below supply_low_fraction: degraded
    VALVE_NOT_FOLLOWING = 1 << 9
    BUS_ERROR = 1 << 10  # send or receive errors on the bus
    VALVE_LOST = 1 << 11  # a CANopen valve's heartbeat late, or not OPERATIONAL
    CPU_STARVED = 1 << 12  # a sample read more than half a period after it arrived
    PRESSURE_OFFSET = 1 << 13  # a chamber pressure reading stepped or drifted: its offset out
    SETPOINT_LOST = 1 << 14  # the bus setpoint silent for its timeout: the reference holds
    PARAMETER_CHANGE = 1 << 15  # the estimator saw a payload or load change: re-learning


#: The flags that report events since the last status frame.
EVENT_FLAGS = (FaultFlag.CRC_ERROR | FaultFlag.COUNTER_ANOMALY | FaultFlag.DEADLINE_MISS
               | FaultFlag.BUS_ERROR | FaultFlag.CPU_STARVED | FaultFlag.PARAMETER_CHANGE)
#: Each flag's value as a plain int, by the flag's name (``FAULT_BITS.CRC_ERROR``).
FAULT_BITS = SimpleNamespace(**{f.name: int(f) for f in FaultFlag})
#: Each flag in words, as the DBC's comment on FaultFlags says it.
FAULT_WORDS = {
    FaultFlag.ENCODER_STALE: "encoder stale",
    FaultFlag.PRESSURES_STALE: "pressures stale",
    FaultFlag.CRC_ERROR: "CRC error",
    FaultFlag.COUNTER_ANOMALY: "counter anomaly",
    FaultFlag.DEADLINE_MISS: "deadline miss",
    FaultFlag.VALVE_STATUS_STALE: "valve status stale",
    FaultFlag.NO_COMPLETE_SAMPLE: "no complete sample",
    FaultFlag.SENSOR_IMPLAUSIBLE: "sensor implausible",
    FaultFlag.SUPPLY_LOW: "supply low",
    FaultFlag.VALVE_NOT_FOLLOWING: "valve not following",
    FaultFlag.BUS_ERROR: "bus error",
    FaultFlag.VALVE_LOST: "valve lost",
    FaultFlag.CPU_STARVED: "CPU starved",
    FaultFlag.PRESSURE_OFFSET: "pressure offset taken out",
    FaultFlag.SETPOINT_LOST: "setpoint lost",
    FaultFlag.PARAMETER_CHANGE: "parameter change",
}


def fault_words(flags: int) -> tuple[str, ...]:
    """The set bits of a FaultFlags value in words, lowest bit first (``bit N`` for a
    bit the DBC does not define)."""
    words = {int(f): w for f, w in FAULT_WORDS.items()}
    return tuple(words.get(1 << b, f"bit {b}") for b in range(16) if flags >> b & 1)


def mode_name(mode: int) -> str:
    """A GatewayMode in lower case (``run``), or ``mode N`` for a value the DBC lacks."""
    try:
        return GatewayMode(mode).name.lower()
    except ValueError:
        return f"mode {mode}"


class Parameter(IntEnum):
    """``ParameterEstimate.EstimateIndex`` and ``PlantTruth.TruthIndex``: the entries of
    theta (the estimator's order), by their names in the paper's notation."""

    I = 0  # noqa: E741  (inertia, kg m^2)
    f = 1  # Coulomb friction, N m
    Bf = 2  # viscous friction, N m s/rad
    d1n = 3  # nominal load disturbance, N m
    G0 = 4  # gravity torque at the horizontal, N m
    inv_beta = 5  # 1 / bulk modulus, 1/Pa
    d21n = 6  # chamber A flow disturbance, m^3/s
    d22n = 7  # chamber B flow disturbance, m^3/s


#: The names of theta's entries, in order.
PARAMETER_NAMES = tuple(p.name for p in Parameter)
