"""Linux SocketCAN (``vcan0`` in SITL, ``can0`` on a car); the bitrate is set with ``ip link`` and only checked here."""
from __future__ import annotations

import json
import shutil
import subprocess

import can

from base.errors import BusError
from hal.backends.rcvbuf import grow_receive_buffer_of
from hal.bus import CanBus
from hal.config import CanConfig


class SocketcanBus(CanBus):
    """Linux SocketCAN; filters go to the kernel (``CAN_RAW_FILTER``)."""

    interface = "socketcan"
    _reuse_tx_message = True
    _kernel_filters = True

    def _open(self, cfg: CanConfig, channel: str) -> can.BusABC:
        if cfg.bitrate is not None:
            check_socketcan_bitrate(channel, cfg.bitrate)
        bus = can.Bus(interface="socketcan", channel=channel, receive_own_messages=False, **cfg.options)
        try:
            grow_receive_buffer_of(bus.fileno())
        except OSError:
            bus.shutdown()
            raise
        return bus


def check_socketcan_bitrate(channel: str, bitrate: int) -> None:
    """Refuse a real CAN interface whose bitrate differs from the configured one.

    A ``vcan`` interface has no bitrate and passes. When ``ip`` is missing or
    says nothing about bit timing the check is skipped.

    Raises
    ------
    BusError
        The interface runs at another bitrate (the message says the ``ip`` commands to fix it).
    """
    if shutil.which("ip") is None:
        return
    out = subprocess.run(["ip", "-details", "-json", "link", "show", "dev", channel],
                         capture_output=True, text=True)
    if out.returncode != 0:
        raise BusError(f"no CAN interface {channel}: {out.stderr.strip()}")
    try:
        info = json.loads(out.stdout)[0].get("linkinfo", {})
    except (ValueError, IndexError, AttributeError):
        return
    if info.get("info_kind") != "can":
        return
    got = info.get("info_data", {}).get("bittiming", {}).get("bitrate")
    if got is not None and int(got) != bitrate:
        raise BusError(f"{channel} runs at {got} bit/s but the config says {bitrate}: run "
                       f"'ip link set {channel} down; ip link set {channel} type can bitrate {bitrate} "
                       f"restart-ms 100; ip link set {channel} up'")
