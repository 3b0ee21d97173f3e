"""AUTOSAR E2E profile 2 for the contract's frames: the one rule both processes apply.

Layout of a protected 8-byte frame: byte 0 is the CRC, the low nibble of byte 1 the
alive counter ``c``. The CRC is CRC-8/AUTOSAR (``CRC8H2F``: polynomial 0x2F, initial
and final XOR 0xFF; computed by ``fastcrc``) over bytes 1..7 followed by one byte of
the message's data-ID list, ``DataIDList[c]`` (profile 2's protection against
masquerading: a frame replayed under another message's ID, or with another counter,
fails its CRC).

Each message's list comes from an 8-bit base, its data ID::

    DataIDList[c] = (data_id + 16 c) mod 256,   c = 0..15

so two lists agree at a counter value only when the bases are equal; the frames of two
messages with different bases never pass each other's check. The base is the message's
``E2EDataID`` attribute in the DBC (``BA_ "E2EDataID" BO_ <id> <0..255>;``) or, where a
message has none, the 11-bit CAN ID folded to 8 bits, ``(id mod 256) XOR (id div 256) x
32`` (the 3 high ID bits onto bits 5-7: 0x101, 0x201, 0x301 give 0x21, 0x41, 0x61). Two
protected messages of one DBC with the same base are refused when it is loaded
(:class:`E2EConfig`): set ``E2EDataID`` on one of them.

A message is protected when the DBC gives it the CRC and counter signals named after
it, ``<Message>_CRC`` (byte 0) and ``<Message>_Counter`` (bits 8-11): ``Encoder_CRC``,
``Encoder_Counter``. Named so, every signal name of the DBC is unique, as AUTOSAR tools
(an ARXML export) require.

Cross-checked against ``autosar-e2e`` (the maintained C implementation of the AUTOSAR
profiles) in ``tests/test_codec.py``.
"""

from __future__ import annotations

from typing import Any, Iterable

import numpy as np

from fastcrc import crc8
from numba import njit

from .errors import HilError

#: The alive counter's width (bits): every counter of the project's frames, the E2E
#: one (bits 8-11 of a protected message) and the command's source counter alike.
COUNTER_BITS = 4
#: Counters run 0 .. ``COUNTER_MODULO - 1`` and wrap: a step is ``(new - old) %
#: COUNTER_MODULO``.
COUNTER_MODULO = 1 << COUNTER_BITS
#: A counter's bits in its nibble: ``value & COUNTER_MASK``.
COUNTER_MASK = COUNTER_MODULO - 1

#: The DBC attribute that sets a message's 8-bit data ID (the base of its list).
DATA_ID_ATTRIBUTE = "E2EDataID"

_BYTES = [bytes((b,)) for b in range(256)]


class E2EConfigError(HilError, ValueError):
    """The DBC's E2E configuration is unusable (a data ID shared, out of range)."""


def crc_signal(message_name: str) -> str:
    """The name of a protected message's CRC signal (byte 0)."""
    return f"{message_name}_CRC"


def counter_signal(message_name: str) -> str:
    """The name of a protected message's alive counter signal (bits 8-11)."""
    return f"{message_name}_Counter"


def is_protected(message: Any) -> bool:
    """Whether a cantools message carries its E2E CRC and counter signals."""
    names = {s.name for s in message.signals}
    return crc_signal(message.name) in names and counter_signal(message.name) in names


#: Where profile 2 puts each E2E signal: (start bit, length) in Intel byte order,
#: unsigned, integer: the CRC is byte 0, the alive counter the low nibble of byte 1.
CRC_LAYOUT, COUNTER_LAYOUT = (0, 8), (8, 4)


def layout_problem(message: Any) -> str | None:
    """Why a protected message's CRC or counter signal is not where the E2E rule reads
    and writes it (8 bytes, the CRC 8 bits at bit 0, the counter 4 bits at bit 8, both
    unsigned Intel integers), or None."""
    if message.length != 8:
        return f"message {message.name}: an E2E-protected message is 8 bytes, not {message.length}"
    signals = {s.name: s for s in message.signals}
    for name, (start, length), what in ((crc_signal(message.name), CRC_LAYOUT, "CRC"),
                                        (counter_signal(message.name), COUNTER_LAYOUT,
                                         "alive counter")):
        sig = signals[name]
        if (sig.start, sig.length, sig.byte_order, sig.is_signed, sig.is_float) != \
                (start, length, "little_endian", False, False):
            return (f"message {message.name}: signal {name}: the E2E {what} is {length} "
                    f"bits from bit {start} ({start}|{length}@1+), got {sig.start}|"
                    f"{sig.length}@{1 if sig.byte_order == 'little_endian' else 0}"
                    f"{'-' if sig.is_signed else '+'}{' float' if sig.is_float else ''}")
        if (float(sig.scale), float(sig.offset)) != (1.0, 0.0):
            return (f"message {message.name}: signal {name}: the E2E {what} has factor 1 "
                    f"and offset 0, got ({sig.scale},{sig.offset})")
    return None


def folded_data_id(frame_id: int) -> int:
    """The default data ID of an 11-bit ``frame_id``: its low byte XOR its 3 high bits
    moved to bits 5-7."""
    return ((frame_id & 0xFF) ^ ((frame_id >> 8) << 5)) & 0xFF


def data_id_list(data_id: int) -> bytes:
    """Profile 2's ``DataIDList`` (16 bytes, one per counter value) of a data ID."""
    return bytes((data_id + 16 * c) & 0xFF for c in range(16))


def crc(data_id: int, data: bytes | bytearray) -> int:
    """The CRC of an 8-byte frame under ``data_id``, at the counter in its byte 1."""
    return crc8.autosar(bytes(data[1:8]) + _BYTES[(data_id + 16 * (data[1] & COUNTER_MASK)) & 0xFF])


def protect(data_id: int, payload: bytearray, counter: int) -> bytes:
    """Set the alive counter and the CRC of an 8-byte payload, in place; return it as
    bytes."""
    payload[1] = (payload[1] & 0xF0) | (counter & COUNTER_MASK)
    payload[0] = crc(data_id, payload)
    return bytes(payload)


def ok_columns(data_id: int, data: np.ndarray) -> np.ndarray:
    """Whether each row of ``data`` (``(n, 8)`` uint8, a frame a row) carries its CRC
    under ``data_id``: the same CRC, table-driven in numpy."""
    c = np.full(len(data), 0xFF, dtype=np.uint8)
    for i in range(1, 8):
        c = _CRC8_TABLE[c ^ data[:, i]]
    ids = np.frombuffer(data_id_list(data_id), dtype=np.uint8)[data[:, 1] & COUNTER_MASK]
    return (_CRC8_TABLE[c ^ ids] ^ 0xFF) == data[:, 0]


def _attribute(message: Any) -> int | None:
    attrs = getattr(getattr(message, "dbc", None), "attributes", None) or {}
    attr = attrs.get(DATA_ID_ATTRIBUTE)
    if attr is None:
        return None
    value = attr.value
    if not isinstance(value, int) or not 0 <= value <= 255:
        raise E2EConfigError(f"message {message.name}: {DATA_ID_ATTRIBUTE} must be an "
                             f"integer 0..255, got {value!r}")
    return value


def message_data_id(message: Any) -> int:
    """A cantools message's data ID: its ``E2EDataID`` attribute, else its folded ID."""
    base = _attribute(message)
    return folded_data_id(message.frame_id) if base is None else base


class E2EConfig:
    """The data IDs of one DBC's protected messages, and the checks and protection that
    use them. Pure: bytes in, bytes or a verdict out.

    Raises
    ------
    E2EConfigError
        When two protected messages share a data ID, an ``E2EDataID`` is not 0..255, or
        a CRC or counter signal is not where the rule has it (:func:`layout_problem`).
    """

    def __init__(self, messages: Iterable[Any]) -> None:
        self.data_ids: dict[int, int] = {}
        names: dict[int, str] = {}
        for m in messages:
            if not is_protected(m):
                continue
            why = layout_problem(m)
            if why is not None:
                raise E2EConfigError(why)
            base = message_data_id(m)
            if base in names:
                raise E2EConfigError(
                    f"messages {names[base]} and {m.name} share the E2E data ID "
                    f"0x{base:02X}: a frame of one would pass the other's check (set "
                    f'BA_ "{DATA_ID_ATTRIBUTE}" BO_ {m.frame_id} <0..255>; on one)')
            names[base] = m.name
            self.data_ids[m.frame_id] = base

    @classmethod
    def from_dbc(cls, db: Any) -> "E2EConfig":
        return cls(db.messages)

    def protects(self, frame_id: int) -> bool:
        return frame_id in self.data_ids

    def data_id(self, frame_id: int) -> int:
        """The data ID of ``frame_id``: its message's, or the folded ID for a frame the
        DBC does not protect."""
        base = self.data_ids.get(frame_id)
        return folded_data_id(frame_id) if base is None else base

    def data_id_list(self, frame_id: int) -> bytes:
        """The 16-byte ``DataIDList`` of ``frame_id``."""
        return data_id_list(self.data_id(frame_id))

    def crc(self, frame_id: int, data: bytes | bytearray) -> int:
        return crc(self.data_id(frame_id), data)

    def protect(self, frame_id: int, payload: bytearray, counter: int) -> bytes:
        return protect(self.data_id(frame_id), payload, counter)

    def ok(self, frame_id: int, data: bytes) -> bool:
        """Whether byte 0 is the CRC of the rest under the message's data-ID list."""
        return crc(self.data_id(frame_id), data) == data[0]

    def ok_columns(self, frame_id: int, data: np.ndarray) -> np.ndarray:
        return ok_columns(self.data_id(frame_id), data)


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


@njit(cache=True)
def crc_compiled(table: np.ndarray, data_id: int, data) -> int:  # pragma: no cover - compiled
    """:func:`crc` for compiled callers (a frame's check and protection inside one
    compiled call): ``table`` is :data:`CRC8_TABLE`, ``data`` 8 bytes (bytes or uint8)."""
    c = 0xFF
    for i in range(1, 8):
        c = table[c ^ data[i]]
    return table[c ^ ((data_id + 16 * (data[1] & COUNTER_MASK)) & 0xFF)] ^ 0xFF


#: The table of CRC-8/AUTOSAR's register update, for :func:`crc_compiled`.
CRC8_TABLE = _CRC8_TABLE
