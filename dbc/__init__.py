"""What both processes share that is not control or plant logic: the contract's files
and how they are read (:func:`read_dbc`), its value tables as enums
(:mod:`hydraulic_hil_dbc.values`), the E2E rule (:mod:`hydraulic_hil_dbc.e2e`), time on
the wire (:mod:`hydraulic_hil_dbc.wire`), J1939 (:mod:`hydraulic_hil_dbc.j1939`), the
bus and TOML plumbing of both command lines (:mod:`hydraulic_hil_dbc.can_bus`,
:mod:`hydraulic_hil_dbc.toml_tables`), real-time scheduling
(:mod:`hydraulic_hil_dbc.realtime`), the root of the project's errors
(:class:`HilError`), and where compiled code is cached.

A package (installed as ``hydraulic_hil_dbc``) so that a wheel carries the DBC files,
device profiles and EDS, and both sides find them wherever the project is installed.
Imported first by both packages, it also points numba's cache somewhere writable when
the installation is not (a read-only root file system, a container): numba's
``cache=True`` otherwise raises at import (``cannot cache function ...: no locator
available``) when neither the package folder nor the user's cache folder can be written.
"""

import logging
import math
import os
import re
import tempfile
import warnings
from pathlib import Path

from .errors import HilError  # noqa: F401  (the root of the project's errors)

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


_announcing = False  # announce_compiles' listener is registered


def announce_compiles(say) -> None:
    """Say it, once, when numba compiles (not when it loads from its cache): the first
    run after an install compiles the control code, about a minute on two cores, before
    anything else shows. ``say(line)`` gets one line at the first compile and one when
    the compiling has stopped for a second; the command lines call this before their
    work (never for ``--help``: it imports numba); once per process, the first ``say``
    kept."""
    global _announcing
    if _announcing:
        return
    _announcing = True
    import threading
    import time

    from numba.core import event

    state = {"depth": 0, "start": None, "end": 0.0}
    lock = threading.Lock()

    def watch() -> None:
        while True:
            time.sleep(0.25)
            with lock:
                if state["depth"] == 0 and time.monotonic() - state["end"] > 1.0:
                    say(f"compiled in {state['end'] - state['start']:.0f} s (numba: later "
                        "runs load it from the cache)")
                    return

    class Listener(event.Listener):
        def on_start(self, ev: event.Event) -> None:
            with lock:
                state["depth"] += 1
                if state["start"] is not None:
                    return
                state["start"] = time.monotonic()
            say("compiling the control code with numba, once (about a minute on two "
                "cores; cached for later runs)...")
            threading.Thread(target=watch, name="compile-watch", daemon=True).start()

        def on_end(self, ev: event.Event) -> None:
            with lock:
                state["depth"] -= 1
                state["end"] = time.monotonic()

    event.register("numba:compile", Listener())


#: The DBC attribute of a cycle time in microseconds, for messages faster than 1 ms
#: (``GenMsgCycleTime`` is an INT in milliseconds, as DBC tools expect).
CYCLE_US_ATTRIBUTE = "GenMsgCycleTimeUs"
#: The DBC attribute of a cycle time in milliseconds.
CYCLE_MS_ATTRIBUTE = "GenMsgCycleTime"
#: The longest cycle time a message may declare (s): beyond it no loop or timeout of
#: either process means anything (an hour).
MAX_CYCLE_S = 3600.0
#: The largest DBC file read (bytes): a whole vehicle's is a few MB; beyond this it is
#: not a DBC (cantools' parser would take minutes to say so).
MAX_DBC_BYTES = 32 * 2**20


def one_line(text: str) -> str:
    """An error message as one line of printable text (both command lines' ``error:
    ...``): whatever a parser quoted from a bad file cannot spread over lines or reach
    the terminal as control codes."""
    text = " ".join(part.strip() for part in text.splitlines() if part.strip())
    return "".join(c if c.isprintable() else f"\\x{ord(c):02x}" if ord(c) < 256
                   else f"\\u{ord(c):04x}" for c in text)


def binary_dbc_problem(path: str | Path) -> str | None:
    """``path: not a DBC file (binary data at byte N)`` where the file holds control
    codes, not text (cantools reads any byte, cp1252, and its parser would quote them);
    None otherwise, also when it cannot be read or is too large (the DBC loader names
    those)."""
    try:
        if Path(path).stat().st_size > MAX_DBC_BYTES:
            return None
        data = Path(path).read_bytes()
    except OSError:
        return None
    bad = re.search(rb"[\x00-\x08\x0e-\x1f\x7f]", data)
    return None if bad is None else f"{path}: not a DBC file (binary data at byte {bad.start()})"


class CycleTimeError(HilError, ValueError):
    """A message's cycle-time attribute is no usable cycle time (negative, not a
    number, beyond :data:`MAX_CYCLE_S`)."""


def _number(value) -> float | None:
    if isinstance(value, bool) or not isinstance(value, (int, float)):
        try:
            return float(str(value))
        except ValueError:
            return None
    return float(value)


def cycle_time_problem(message) -> str | None:
    """Why a cantools message's cycle time is unusable, naming the attribute; None when
    it is usable or absent (absent or 0: the message is not cyclic)."""
    attrs = getattr(getattr(message, "dbc", None), "attributes", None) or {}
    us = attrs.get(CYCLE_US_ATTRIBUTE)
    for name, value, unit in ((CYCLE_US_ATTRIBUTE, None if us is None else us.value, 1e-6),
                              (CYCLE_MS_ATTRIBUTE, message.cycle_time, 1e-3)):
        if value is None:
            continue
        v = _number(value)
        if v is None or not math.isfinite(v):
            return f"{name} {value!r} is not a number"
        if v < 0:
            return (f"{name} {value!r}: a cycle time must be a positive number of "
                    f"{'us' if unit < 1e-3 else 'ms'} (0 or none: not cyclic)")
        if v * unit > MAX_CYCLE_S:
            return f"{name} {value!r}: more than {MAX_CYCLE_S:g} s, no cycle time"
    return None


def cycle_time_s(message) -> float | None:
    """A cantools message's cycle time (s): its ``GenMsgCycleTimeUs`` attribute where set,
    else ``GenMsgCycleTime`` (ms); None for a message without one (or 0: not cyclic).

    Raises
    ------
    CycleTimeError
        Naming the message and the attribute when the cycle time is unusable
        (:func:`cycle_time_problem`; :func:`read_dbc` refuses such a file first).
    """
    why = cycle_time_problem(message)
    if why is not None:
        raise CycleTimeError(f"message {message.name}: {why}")
    attrs = getattr(getattr(message, "dbc", None), "attributes", None) or {}
    us = attrs.get(CYCLE_US_ATTRIBUTE)
    if us is not None and us.value:
        return float(us.value) / 1e6
    return float(message.cycle_time) / 1e3 if message.cycle_time else None


def no_cycle_time(message) -> str:
    """Why a message that must be cyclic has no cycle time, for an error: no attribute,
    or one of 0 (not cyclic)."""
    attrs = getattr(getattr(message, "dbc", None), "attributes", None) or {}
    for name in (CYCLE_US_ATTRIBUTE, CYCLE_MS_ATTRIBUTE):
        if name in attrs:
            return (f"has {name} {attrs[name].value!r} (not cyclic): set its cycle time "
                    f'(BA_ "{CYCLE_MS_ATTRIBUTE}" BO_ {message.frame_id} <ms>;)')
    return (f'has no {CYCLE_MS_ATTRIBUTE} (BA_ "{CYCLE_MS_ATTRIBUTE}" BO_ '
            f"{message.frame_id} <ms>;)")


#: The keywords a line of a DBC file starts with (the first one decides whether the
#: file is handed to cantools' parser at all).
DBC_KEYWORDS = frozenset((
    "VERSION", "NS_", "NS_DESC_", "CM_", "BA_DEF_", "BA_", "VAL_", "CAT_DEF_", "CAT_",
    "FILTER", "BA_DEF_DEF_", "EV_DATA_", "ENVVAR_DATA_", "SGTYPE_", "SGTYPE_VAL_",
    "BA_DEF_SGTYPE_", "BA_SGTYPE_", "SIG_TYPE_REF_", "VAL_TABLE_", "SIG_GROUP_",
    "SIG_VALTYPE_", "SIGTYPE_VALTYPE_", "BO_TX_BU_", "BA_DEF_REL_", "BA_REL_",
    "BA_DEF_DEF_REL_", "BU_SG_REL_", "BU_EV_REL_", "BU_BO_REL_", "SG_MUL_VAL_", "BS_",
    "BU_", "BO_", "SG_", "EV_"))
_NUMBER = re.compile(r"[-+]?(?:0[xX][0-9a-fA-F]+|(?:\d+\.?\d*|\.\d+)(?:[eE][-+]?\d+)?)")
_ATTR_DEF = re.compile(r'BA_DEF_\s+(?:BU_|BO_|SG_|EV_)?\s*"([^"]*)"\s+(INT|HEX|FLOAT)\b')
_MESSAGE = re.compile(r"^BO_\s+(\d+)\s+(\w+)", re.MULTILINE)
_ATTR = re.compile(r'(BA_|BA_DEF_DEF_)\s+"([^"]*)"\s+(.*?)\s*;\s*$')


def _dbc_text(raw: bytes) -> str:
    """A DBC file's text: UTF-8 where it starts with a byte-order mark (which is not
    part of the text), else cp1252 as cantools reads DBCs (undecodable bytes replaced)."""
    if raw.startswith(b"\xef\xbb\xbf"):
        return raw[3:].decode("utf-8", errors="replace")
    return raw.decode("cp1252", errors="replace")


def _text_problem(text: str) -> str | None:
    """What makes a file's text no DBC, before cantools parses it: a first line that is
    no DBC keyword, an attribute value no number where its definition says INT, HEX or
    FLOAT, a fractional or negative ``GenMsgCycleTime``."""
    lines = text.splitlines()
    for n, line in enumerate(lines, 1):
        stripped = line.strip()
        if not stripped or stripped.startswith("//"):
            continue
        word = re.match(r"[^\s:\"]*", stripped).group(0)
        if word not in DBC_KEYWORDS:
            return (f"not a DBC file: line {n} starts with {stripped[:40]!r} (a DBC starts "
                    f"with VERSION, NS_, BU_, BO_ or another DBC keyword)")
        break
    numeric = {m.group(1): m.group(2) for m in _ATTR_DEF.finditer(text)}
    messages = {m.group(1): m.group(2) for m in _MESSAGE.finditer(text)}
    for n, line in enumerate(lines, 1):
        if not line.startswith("BA_"):
            continue
        m = _ATTR.match(line.strip())
        if m is None or m.group(2) not in numeric:
            continue
        kind, name, rest = m.group(1), m.group(2), m.group(3)
        value = rest.split()[-1] if rest.split() else ""
        where = f"line {n}: {kind} \"{name}\"" + (
            f" {' '.join(rest.split()[:-1])}" if len(rest.split()) > 1 else "")
        on = re.match(r"BO_\s+(\d+)", rest)
        if on is not None and on.group(1) in messages:
            where += f" ({messages[on.group(1)]})"
        if not _NUMBER.fullmatch(value):
            return (f"{where}: {value!r} is not a number ({name} is an "
                    f"{numeric[name]} attribute)")
        if name in (CYCLE_MS_ATTRIBUTE, CYCLE_US_ATTRIBUTE) and "x" not in value.lower():
            v = float(value)
            unit = "ms" if name == CYCLE_MS_ATTRIBUTE else "us"
            if v != int(v):
                hint = (f" (a cycle under 1 ms: {CYCLE_US_ATTRIBUTE}, in us)"
                        if name == CYCLE_MS_ATTRIBUTE else "")
                return f"{where}: {value} is not a whole number of {unit}{hint}"
            if v < 0:
                return (f"{where}: {value}: a cycle time must be a positive number of "
                        f"{unit} (0: not cyclic)")
    return None


def _duplicates(db) -> str | None:
    """Two messages of one DBC under one frame ID (or one name): cantools keeps the last."""
    ids: dict[tuple[int, bool], str] = {}
    names: set[str] = set()
    for m in db.messages:
        key = (m.frame_id, bool(m.is_extended_frame))
        if key in ids:
            return (f"messages {ids[key]} and {m.name} have the same frame ID "
                    f"0x{m.frame_id:03X}: a frame of that ID can be only one of them")
        if m.name in names:
            return f"two messages are named {m.name}"
        ids[key] = m.name
        names.add(m.name)
    return None


class _Quiet(logging.Filter):
    """cantools' warnings about messages it overwrites: :func:`read_dbc` refuses those
    files in one line of its own."""

    def filter(self, record: logging.LogRecord) -> bool:
        return not str(record.msg).startswith("Overwriting message")


def read_dbc(path: str | Path, error: type[Exception], strict: bool = True):
    """A DBC file loaded by cantools, with its E2E data IDs checked
    (:mod:`hydraulic_hil_dbc.e2e`); ``error`` naming the file when it cannot be read,
    parsed or checked.

    Before cantools parses it, a file over :data:`MAX_DBC_BYTES` or whose first line is
    no DBC keyword is refused (the parser takes minutes to fail on
    megabytes of text); a UTF-8 byte-order mark is dropped. After, every message's
    cycle time is checked (:func:`cycle_time_problem`), two messages on one frame ID
    refused, and the E2E signals' layout and data IDs checked.

    ``strict`` (the project's own DBCs): cantools' strict mode, so an overlapping signal
    or one past its message's length anywhere refuses the file, as does a signal no
    codec can carry (:func:`signal_problem`). Without (a user's
    machine, whose DBC describes a whole vehicle): loaded as cantools loads real files
    (``strict=False``); the messages a device profile maps are then checked one by one
    (:func:`strict_problem`), the rest only named in a warning.
    """
    import cantools

    from . import e2e

    path = Path(path)
    try:
        size = path.stat().st_size
        if size > MAX_DBC_BYTES:
            raise error(f"{path}: not a DBC file: {size / 2**20:.0f} MiB (a DBC is at most "
                        f"{MAX_DBC_BYTES // 2**20} MiB)")
        raw = path.read_bytes()
    except OSError as exc:
        raise error(f"cannot read DBC {path}: {exc.strerror or exc}") from exc
    logger = logging.getLogger("cantools.database.can.database")
    quiet = _Quiet()
    logger.addFilter(quiet)
    try:
        if path.suffix.lower() == ".dbc":
            text = _dbc_text(raw)
            why = _text_problem(text)
            if why is not None:
                raise error(f"{path}: {why}")
            db = cantools.database.load_string(text, database_format="dbc", strict=strict)
        else:
            db = cantools.database.load_file(str(path), strict=strict)
    except error:
        raise
    except OSError as exc:
        raise error(f"cannot read DBC {path}: {exc.strerror or exc}") from exc
    except Exception as exc:  # cantools raises several parser errors
        raise error(f"{path}: invalid DBC: {exc}") from exc
    finally:
        logger.removeFilter(quiet)
    why = _duplicates(db)
    if why is not None and not strict:  # a user's DBC: the profile's own are checked
        logging.getLogger(__name__).warning("warning: %s: %s (cantools keeps the last)",
                                            path, why)
        why = None
    for m in db.messages:
        if why is not None:
            break
        why = cycle_time_problem(m)
        if why is None and strict:
            why = signal_problem(m)
        if why is not None:
            why = f"message {m.name}: {why}"
    if why is not None:
        raise error(f"{path}: {why}")
    try:
        e2e.E2EConfig.from_dbc(db)
    except e2e.E2EConfigError as exc:
        raise error(f"{path}: {exc}") from exc
    return db


def signal_problem(message) -> str | None:
    """What no codec can carry in a message's signals, or None: a factor of 0 or not
    finite (no raw value for a physical one), an offset not finite, an IEEE float signal
    (``SIG_VALTYPE_``) of other than 32 or 64 bits."""
    for sig in message.signals:
        scale, offset = _number(sig.scale), _number(sig.offset)
        if scale is None or not math.isfinite(scale) or scale == 0:
            return f"signal {sig.name}: factor {sig.scale!r}: must be a finite number, not 0"
        if offset is None or not math.isfinite(offset):
            return f"signal {sig.name}: offset {sig.offset!r}: must be a finite number"
        if sig.is_float and sig.length not in (32, 64):
            return (f"signal {sig.name}: an IEEE float (SIG_VALTYPE_) of {sig.length} bits: "
                    f"a float signal is 32 or 64 bits")
        if sig.length < 1:
            return f"signal {sig.name}: {sig.length} bits"
    return None


def strict_problem(message) -> str | None:
    """What cantools' strict mode refuses in one message (overlapping signals, a signal
    past the message's length), or what no codec can carry (:func:`signal_problem`), or
    None."""
    try:
        message.refresh(strict=True)
    except Exception as exc:  # cantools raises its Error with the reason
        return str(exc)
    finally:
        message.refresh(strict=False)
    return signal_problem(message)
