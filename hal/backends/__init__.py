"""The backend table: one module per python-can interface the HAL knows, imported only when chosen.

Each backend is a :class:`hal.bus.CanBus` subclass that overrides :meth:`~hal.bus.CanBus._open`
(``udp_multicast``, which reads and writes its socket itself, also its I/O hooks). An interface
name not in :data:`BACKENDS` goes to :mod:`hal.backends.passthrough`.
"""
from __future__ import annotations

import importlib
from typing import TYPE_CHECKING, NamedTuple

from base.errors import BusError

if TYPE_CHECKING:
    from hal.bus import CanBus


class UnsafeNetworkError(BusError):
    """``udp_multicast`` was asked for outside a private network namespace (it would reach the real network)."""


class Backend(NamedTuple):
    """One row of :data:`BACKENDS`: where the class is, and the channel used when the config gives none."""

    module: str
    cls: str
    default_channel: str


BACKENDS: dict[str, Backend] = {
    "socketcan": Backend("hal.backends.socketcan", "SocketcanBus", "vcan0"),
    "udp_multicast": Backend("hal.backends.udp_multicast", "UdpMulticastBus", "239.74.163.2"),
    "virtual": Backend("hal.backends.virtual", "VirtualBus", "dualbeacon"),
}
"""Interface name -> backend; any other python-can interface goes to :data:`PASSTHROUGH`."""

PASSTHROUGH = Backend("hal.backends.passthrough", "PassThroughBus", "")

DEFAULT_CHANNELS: dict[str, str] = {name: b.default_channel for name, b in BACKENDS.items()}
"""Channel used when the config gives none."""


def backend_class(interface: str) -> "type[CanBus]":
    """The :class:`~hal.bus.CanBus` subclass for ``interface``, its module imported now."""
    row = BACKENDS.get(interface, PASSTHROUGH)
    return getattr(importlib.import_module(row.module), row.cls)
