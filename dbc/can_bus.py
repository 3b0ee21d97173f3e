"""Opening the CAN bus both command lines name with python-can's own options
(``can.cli``: ``-i``, ``-c``, ``-b``, ``--bus-kwargs``, the config file, the environment),
with one clear error when it cannot be opened.

Each side passes its own error class (``gateway.cli.BusError``,
``plant_emulator.cli.BusError``), so its CLI reports one line, ``error: ...``.
"""

from __future__ import annotations

import argparse
from pathlib import Path

import can
import can.cli


def interface_down(interface: str | None, channel: str | None) -> str | None:
    """Why a SocketCAN channel cannot carry frames (missing or down), or None if it can
    (and for any other interface, which python-can itself judges when it opens it)."""
    if interface != "socketcan" or not channel:
        return None
    try:
        flags = int(Path(f"/sys/class/net/{channel}/flags").read_text(), 16)
    except (OSError, ValueError):
        return f"no such CAN interface {channel!r}"
    return None if flags & 0x1 else f"CAN interface {channel} is down (ip link set up {channel})"


def open_bus(args: argparse.Namespace, error: type[Exception], **kwargs) -> can.BusABC:
    """The bus named by python-can's standard options in ``args`` (``kwargs`` go to it);
    ``error`` naming the interface and the cause when it cannot be opened."""
    interface, channel = getattr(args, "interface", None), getattr(args, "channel", None)
    why = interface_down(interface, channel)
    if why:
        raise error(f"cannot open CAN bus: {why}")
    try:
        return can.cli.create_bus_from_namespace(args, **kwargs)
    except (argparse.ArgumentError, can.CanError, ValueError, OSError, ImportError) as exc:
        cause = exc.__cause__ if isinstance(exc, argparse.ArgumentError) and exc.__cause__ \
            else exc
        where = " ".join(str(v) for v in (interface, channel) if v)
        if not where:  # python-can's own message names neither the options nor the files
            raise error("cannot open CAN bus: none configured (give -i INTERFACE -c CHANNEL, "
                        "e.g. -i socketcan -c vcan0, or set CAN_INTERFACE and CAN_CHANNEL, "
                        f"or write them in ~/.canrc's [default]): {cause}") from exc
        raise error(f"cannot open CAN bus {where}: {cause}") from exc
