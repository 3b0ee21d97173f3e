"""What both processes share that is not control or plant logic: the contract's files
and how they are read (:func:`read_dbc`), its value tables as enums
(:mod:`hydraulic_hil_dbc.values`), the E2E rule (:mod:`hydraulic_hil_dbc.e2e`), time on
the wire (:mod:`hydraulic_hil_dbc.wire`), J1939 (:mod:`hydraulic_hil_dbc.j1939`), the
bus and TOML plumbing of both command lines (:mod:`hydraulic_hil_dbc.can_bus`,
:mod:`hydraulic_hil_dbc.toml_tables`), real-time scheduling
(:mod:`hydraulic_hil_dbc.realtime`), and where compiled code is cached.

A package (installed as ``hydraulic_hil_dbc``) so that a wheel carries the DBC files,
device profiles and EDS, and both sides find them wherever the project is installed.
Imported first by both packages, it also points numba's cache somewhere writable when
the installation is not (a read-only root file system, a container): numba's
``cache=True`` otherwise raises at import (``cannot cache function ...: no locator
available``) when neither the package folder nor the user's cache folder can be written.
"""

import os
import tempfile
import warnings
from pathlib import Path

#: The folder of the shipped DBC, profile and EDS files.
DBC_DIR = Path(__file__).resolve().parent


def _writable(folder: Path) -> bool:
    try:
        folder.mkdir(parents=True, exist_ok=True)
        with tempfile.TemporaryFile(dir=folder):
            return True
    except OSError:
        return False


def ensure_numba_cache() -> None:
    """Set ``NUMBA_CACHE_DIR`` to a writable temporary folder (with a warning) when the
    installed packages' folder and the user's cache folder are both read-only and the
    variable is not set; otherwise leave numba's own choice alone."""
    if os.environ.get("NUMBA_CACHE_DIR") or _writable(DBC_DIR / "__pycache__"):
        return
    home = Path(os.environ.get("XDG_CACHE_HOME") or Path("~/.cache").expanduser())
    if _writable(home / "numba"):
        return
    target = Path(tempfile.gettempdir()) / f"hydraulic-hil-numba-{os.getuid()}"
    os.environ["NUMBA_CACHE_DIR"] = str(target)
    warnings.warn(f"the installation and {home} are read-only: numba caches compiled code "
                  f"in {target} (set NUMBA_CACHE_DIR to choose)", RuntimeWarning, stacklevel=2)


ensure_numba_cache()


#: The DBC attribute of a cycle time in microseconds, for messages faster than 1 ms
#: (``GenMsgCycleTime`` is an INT in milliseconds, as DBC tools expect).
CYCLE_US_ATTRIBUTE = "GenMsgCycleTimeUs"


def cycle_time_s(message) -> float | None:
    """A cantools message's cycle time (s): its ``GenMsgCycleTimeUs`` attribute where set,
    else ``GenMsgCycleTime`` (ms); None for a message without one."""
    attrs = getattr(getattr(message, "dbc", None), "attributes", None) or {}
    us = attrs.get(CYCLE_US_ATTRIBUTE)
    if us is not None and us.value:
        return float(us.value) / 1e6
    return float(message.cycle_time) / 1e3 if message.cycle_time else None


def read_dbc(path: str | Path, error: type[Exception], strict: bool = True):
    """A DBC file loaded by cantools, with its E2E data IDs checked
    (:mod:`hydraulic_hil_dbc.e2e`); ``error`` naming the file when it cannot be read,
    parsed or checked.

    ``strict`` (the project's own DBCs): cantools' strict mode, so an overlapping signal
    or one past its message's length anywhere refuses the file. Without (a user's
    machine, whose DBC describes a whole vehicle): loaded as cantools loads real files
    (``strict=False``); the messages a device profile maps are then checked one by one
    (:func:`strict_problem`), the rest only named in a warning.
    """
    import cantools

    from . import e2e

    try:
        db = cantools.database.load_file(str(path), strict=strict)
    except OSError as exc:
        raise error(f"cannot read DBC {path}: {exc.strerror}") from exc
    except Exception as exc:  # cantools raises several parser errors
        raise error(f"{path}: invalid DBC: {exc}") from exc
    try:
        e2e.E2EConfig.from_dbc(db)
    except e2e.E2EConfigError as exc:
        raise error(f"{path}: {exc}") from exc
    return db


def strict_problem(message) -> str | None:
    """What cantools' strict mode refuses in one message (overlapping signals, a signal
    past the message's length), or None."""
    try:
        message.refresh(strict=True)
    except Exception as exc:  # cantools raises its Error with the reason
        return str(exc)
    finally:
        message.refresh(strict=False)
    return None
