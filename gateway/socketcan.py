"""What the SocketCAN kernel does for the gateway: it keeps other traffic off the loop's
socket, and counts that traffic without the loop reading it.

On a shared bus (a machine's J1939 network, a test bench with a flooding tool) every
frame is delivered to every socket that wants it. A gateway that reads them all in
Python spends its period on frames it throws away, and under a flood its receive buffer
overflows and the kernel drops the loop's own sensor frames with the rest. So:

- the loop's socket gets **receive filters** (``CAN_RAW_FILTER``): the data frames of
  the IDs the gateway reads, each in its frame format (11-bit, or 29-bit where the DBC
  declares the message extended; :func:`loop_filters`); the kernel discards everything
  else before it is queued;
- a second raw socket, the **watch** (:class:`ForeignFrames`), gets the same IDs as
  *inverted* filters, joined (``CAN_INV_FILTER``, ``CAN_RAW_JOIN_FILTERS``, Linux 4.1):
  it receives exactly the frames no DBC message names (other IDs, other frame formats). Its
  receive buffer is the kernel's minimum, so under a flood the kernel drops nearly all
  of them, and **counts** each drop (the socket's ``sk_drops``, read with
  ``SO_MEMINFO``, the counter that ``SO_RXQ_OVFL`` reports). Frames read plus frames
  dropped is every foreign frame on the bus, at any rate, for a few system calls when
  the run ends;
- the loop socket's own drop counter (:func:`kernel_drops`) says when the process fell
  so far behind that the kernel dropped the loop's frames.

Remote frames of the DBC's IDs still reach the loop's socket (its filters leave the RTR
bit out of the mask), where they are counted as unknown frames, as before.
"""

from __future__ import annotations

import errno
import socket
import struct
from typing import Collection, Iterable

from .config import GatewayError

#: ``linux/can.h``: a filter's ID with this bit set matches the frames it would not.
CAN_INV_FILTER = 0x20000000
#: ``asm-generic/socket.h`` and ``linux/sock_diag.h``: the socket's memory counters,
#: of which ``SK_MEMINFO_DROPS`` (the 9th) is the receive-queue drops.
SO_MEMINFO = 55
SK_MEMINFO_DROPS = 8
_MEMINFO = struct.Struct(f"={SK_MEMINFO_DROPS + 1}I")
_FILTER = struct.Struct("=II")  # struct can_filter: can_id, can_mask (host order)
#: The kernel's limit on filters per socket (``CAN_RAW_FILTER_MAX``).
MAX_FILTERS = 512
_STANDARD_DATA_MASK = socket.CAN_SFF_MASK | socket.CAN_EFF_FLAG  # ID and frame format
_EXTENDED_DATA_MASK = socket.CAN_EFF_MASK | socket.CAN_EFF_FLAG
_CANFD_MTU = 72


class FilterError(GatewayError, ValueError):
    """Too many IDs for the kernel's filter list, or an ID its frame format cannot
    carry (above 0x7FF on 11 bits, above 0x1FFFFFFF on 29)."""


def _checked(ids: Iterable[int], extended: Collection[int] = ()) -> list[tuple[int, bool]]:
    out = sorted((i, i in extended) for i in set(ids))
    bad = [i for i, ext in out
           if not 0 <= i <= (socket.CAN_EFF_MASK if ext else socket.CAN_SFF_MASK)]
    if bad:
        raise FilterError(f"not a CAN ID of its frame format: {', '.join(hex(i) for i in bad)}")
    if len(out) > MAX_FILTERS:
        raise FilterError(f"{len(out)} IDs: the kernel takes at most {MAX_FILTERS} filters")
    return out


def loop_filters(ids: Iterable[int], extended: Collection[int] = ()) -> list[dict]:
    """python-can ``can_filters`` that pass the frames of ``ids``, data and remote, and
    nothing else: each an 11-bit ID, or a 29-bit one where it is in ``extended``
    (python-can puts the frame-format bit in the mask, so an 11-bit filter does not
    pass a 29-bit frame of the same number, nor the other way round)."""
    return [{"can_id": i, "can_mask": socket.CAN_EFF_MASK if ext else socket.CAN_SFF_MASK,
             "extended": ext} for i, ext in _checked(ids, extended)]


def foreign_filter_bytes(ids: Iterable[int], extended: Collection[int] = ()) -> bytes:
    """The ``CAN_RAW_FILTER`` value, joined, that passes every frame *except* the data
    frames of ``ids`` in their frame format (29-bit for those in ``extended``): one
    inverted filter per ID (a remote frame of an ID, which the loop's socket receives,
    fails these too)."""
    return b"".join(
        _FILTER.pack(i | socket.CAN_EFF_FLAG | CAN_INV_FILTER, _EXTENDED_DATA_MASK) if ext
        else _FILTER.pack(i | CAN_INV_FILTER, _STANDARD_DATA_MASK)
        for i, ext in _checked(ids, extended))


def kernel_drops(sock: socket.socket) -> int:
    """The frames the kernel dropped because ``sock``'s receive queue was full."""
    raw = sock.getsockopt(socket.SOL_SOCKET, SO_MEMINFO, _MEMINFO.size)
    return _MEMINFO.unpack_from(raw.ljust(_MEMINFO.size, b"\0"))[SK_MEMINFO_DROPS]


class ForeignFrames:
    """The watch: counts the frames on ``channel`` that none of ``known_ids`` names.

    :meth:`poll` reads what is queued, without blocking, and returns the count so far,
    :attr:`read` + :attr:`dropped` (the gateway polls once, when its run ends: with the
    minimal buffer, what it does not read the kernel counts).

    Raises
    ------
    OSError
        When the socket cannot be made (no CAN in this kernel, no such interface); a
        kernel without ``CAN_RAW_JOIN_FILTERS`` (before 4.1) raises too.
    """

    def __init__(self, channel: str, known_ids: Iterable[int],
                 extended: Collection[int] = ()) -> None:
        self.read = 0
        self._sock = socket.socket(socket.AF_CAN, socket.SOCK_RAW, socket.CAN_RAW)
        try:
            self._sock.setsockopt(socket.SOL_SOCKET, socket.SO_RCVBUF, 0)  # the minimum
            value = foreign_filter_bytes(known_ids, extended)
            if value:
                self._sock.setsockopt(socket.SOL_CAN_RAW, socket.CAN_RAW_FILTER, value)
                self._sock.setsockopt(socket.SOL_CAN_RAW, socket.CAN_RAW_JOIN_FILTERS, 1)
            self._sock.setblocking(False)
            self._sock.bind((channel,))
        except OSError:
            self._sock.close()
            raise

    def poll(self) -> int:
        """Read what is queued; return the count so far."""
        while True:
            try:
                self._sock.recv(_CANFD_MTU)
            except BlockingIOError:
                break
            except OSError as exc:  # the interface went down: the loop's socket says so
                if exc.errno != errno.ENETDOWN:
                    raise
                break
            self.read += 1
        return self.count

    @property
    def dropped(self) -> int:
        return kernel_drops(self._sock)

    @property
    def count(self) -> int:
        return self.read + self.dropped

    def close(self) -> None:
        self._sock.close()
