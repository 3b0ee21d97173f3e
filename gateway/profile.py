"""The contract's files on the gateway's side: the DBC (:func:`load_dbc`, the project's
messages checked where it has them: the gateway's diagnostics go out on them) and device
profiles (:mod:`hydraulic_hil_dbc.profile`, the mapping of a machine's messages and
signals, which the emulator reads too), loaded with the gateway's
:class:`~gateway.config.ConfigError`. :mod:`gateway.codec` builds its frames on them."""

from __future__ import annotations

import os
from pathlib import Path

import cantools

from hydraulic_hil_dbc import cycle_time_s, e2e, no_cycle_time, read_dbc
from hydraulic_hil_dbc.values import PARAMETER_NAMES

from hydraulic_hil_dbc.profile import (  # noqa: F401  (the gateway's names for them)
    DBC_DIR, DEFAULT_PROFILE, CanopenSpec, DeviceProfile, J1939Spec, MessageSpec, SignalMap,
    raw_range)
from hydraulic_hil_dbc import profile as _shared

from .config import ConfigError, read_toml

#: The project's DBC; ``HIL_DBC`` in the environment or ``--dbc`` overrides it.
DEFAULT_DBC = DBC_DIR / "hydraulic_hil.dbc"

#: The project's messages and the signals the gateway reads or writes in each.
PROJECT_MESSAGES = {  # after each message's E2E CRC and counter (dbc/e2e.py names them)
    "ValveCommand": ("CommandMode", "Command", "SourceCounter"),
    "Encoder": ("VelocityValid", "Angle", "Velocity"),
    "Pressures": ("PressureA", "PressureB", "PressureSupply"),
    "ValveStatus": ("State", "Lockstep", "SpoolPosition", "CommandsMissed",
                    "CommandsInvalid"),
    "GatewayStatus": ("GatewayMode", "FaultFlags", "SafeStateEntries", "DeadlineMisses",
                      "ComputeTimeMax"),
    "ParameterEstimate": ("EstimateIndex", *(f"Estimate_{n}" for n in PARAMETER_NAMES)),
    "PlantTruth": ("TruthIndex", *(f"True_{n}" for n in PARAMETER_NAMES)),
}

def load_dbc(path: str | Path | None = None, device_messages: bool = True,
             strict: bool = True) -> cantools.database.can.Database:
    """Load the DBC and check it has every message and signal we use.

    With ``device_messages`` (the project's own profile) the DBC must have every message
    of the project's; without (a device profile maps the devices' messages and checks
    them itself) each of them is optional, and checked when present: the gateway's own
    diagnostics (GatewayStatus, ParameterEstimate) go out when the DBC has them.
    ``strict``: cantools' strict mode over the whole file (the project's DBCs); a device
    profile loads its machine's DBC without and checks the messages it maps
    (:func:`gateway.profile.profile_from_dict`).

    Raises
    ------
    ConfigError
        Naming the file and the missing message or signal.
    """
    path = Path(path or os.environ.get("HIL_DBC") or DEFAULT_DBC)
    return check_messages(read_dbc(path, ConfigError, strict), path, device_messages)


def check_messages(db: cantools.database.can.Database, path: str | Path,
                   device_messages: bool = False) -> cantools.database.can.Database:
    """:func:`load_dbc`'s check of the project's messages in ``db`` (read from
    ``path``): all of them with ``device_messages``, else each where present."""
    present = {m.name for m in db.messages}
    for name, signals in PROJECT_MESSAGES.items():
        if name not in present:
            if device_messages:
                raise ConfigError(f"{path}: DBC has no message {name!r}")
            continue
        msg = db.get_message_by_name(name)
        have = {s.name for s in msg.signals}
        for sig in (e2e.crc_signal(name), e2e.counter_signal(name), *signals):
            if sig not in have:
                raise ConfigError(f"{path}: message {name} has no signal {sig!r}")
        if msg.length != 8:
            raise ConfigError(f"{path}: message {name} must be 8 bytes long")
        if not cycle_time_s(msg):
            raise ConfigError(f"{path}: message {name} {no_cycle_time(msg)}")
    return db


def default_profile(db: cantools.database.can.Database) -> DeviceProfile:
    """The project's own profile on ``db`` (the project's DBC, or a variant of it)."""
    return _shared.default_profile(db, ConfigError)


def load_profile(path: str | Path | None = None, dbc: str | Path | None = None) -> DeviceProfile:
    """:func:`hydraulic_hil_dbc.profile.load_profile`, raising :class:`ConfigError`."""
    path = Path(path) if path else DEFAULT_PROFILE
    return profile_from_dict(read_toml(path, "profile"), path, dbc)


def profile_from_dict(data: dict, path: Path, dbc: str | Path | None = None,
                      db: cantools.database.can.Database | None = None) -> DeviceProfile:
    """Validate a parsed profile; ``dbc`` or ``db`` replace the DBC it names."""
    profile = _shared.profile_from_dict(data, path, dbc, db, ConfigError)
    if db is None:
        check_messages(profile.db, profile.dbc)
    return profile
