"""python-can's ``virtual`` interface: in one process; buses with the same channel see each other's frames."""
from __future__ import annotations

import can

from hal.bus import CanBus
from hal.config import CanConfig


class VirtualBus(CanBus):
    """python-can ``virtual``: in-process; buses with the same channel see each other's frames."""

    interface = "virtual"
    _reuse_tx_message = True

    def _open(self, cfg: CanConfig, channel: str) -> can.BusABC:
        return can.Bus(interface="virtual", channel=channel, receive_own_messages=False, **cfg.options)
