"""Any python-can interface the HAL has no backend of its own for: ``can.Bus(interface, channel, bitrate, **options)``."""
from __future__ import annotations

import can

from base.errors import BusError
from hal.bus import CanBus
from hal.config import CanConfig


class PassThroughBus(CanBus):
    """Any other python-can interface: ``can.Bus(interface, channel, bitrate, **options)``; filters in :meth:`recv`."""

    def _open(self, cfg: CanConfig, channel: str) -> can.BusABC:
        if cfg.interface not in can.interfaces.BACKENDS:
            known = ", ".join(sorted(set(can.interfaces.BACKENDS) | {"auto"}))
            raise BusError(f"unknown CAN interface {cfg.interface!r}; known: {known}")
        kwargs = dict(cfg.options)
        if cfg.bitrate is not None:
            kwargs["bitrate"] = cfg.bitrate
        return can.Bus(interface=cfg.interface, channel=channel, **kwargs)
