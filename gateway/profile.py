"""Device profiles on the gateway's side: :mod:`hydraulic_hil_dbc.profile` (the mapping
of a machine's messages and signals, which the emulator reads too) loaded with the
gateway's :class:`~gateway.config.ConfigError`, and a profile's DBC checked for the
project's own messages where it has them (the gateway's diagnostics go out on them:
:func:`gateway.codec.check_messages`)."""

from __future__ import annotations

from pathlib import Path

import cantools

from hydraulic_hil_dbc.profile import (  # noqa: F401  (the gateway's names for them)
    DBC_DIR, DEFAULT_PROFILE, CanopenSpec, DeviceProfile, J1939Spec, MessageSpec, SignalMap,
    raw_range)
from hydraulic_hil_dbc import profile as _shared

from .config import ConfigError, read_toml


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
    from .codec import check_messages

    profile = _shared.profile_from_dict(data, path, dbc, db, ConfigError)
    if db is None:
        check_messages(profile.db, profile.dbc)
    return profile
