"""python-can's ``udp_multicast`` between processes on one machine, with acceptance filters in the kernel.

Opens **only** inside a private network namespace (:func:`hal.netns.in_private_netns`), so nothing
leaves the machine. Default group ``239.74.163.2``. Each standard-id frame travels on its own group,
``channel + 1 + id`` (:func:`hal.idgroups.id_group`), and a socket joins only the groups its filters
pass (all 2048 when unfiltered), as SocketCAN's ``CAN_RAW_FILTER`` filters. Extended-id and error
frames travel on ``channel`` itself, which every socket joins: a plain python-can ``udp_multicast``
listener on ``channel`` sees only those, and any python-can peer's frames reach this bus.
"""
from __future__ import annotations

import itertools
import os
from typing import Any

import can

from hal import netns
from hal.backends import UnsafeNetworkError
from hal.backends.groupsocket import BadDatagram, GroupSocket
from hal.bus import CanBus, Dropped
from hal.config import CanConfig
from hal.datagram import MalformedDatagram, decode_datagram, encode_datagram
from hal.frames import Frame
from hal.idgroups import STANDARD_IDS, id_groups

_TAGS = itertools.count(1)


class UdpMulticastBus(CanBus):
    """python-can ``udp_multicast``, refused outside a private network namespace.

    The socket and the datagram are python-can's own, so any python-can ``udp_multicast`` peer
    interoperates; standard-id frames are written and read on that socket by
    :class:`hal.backends.groupsocket.GroupSocket` with the pure codecs of :mod:`hal.datagram`.
    Extended-id and error frames are sent with python-can's ``send``.
    """

    interface = "udp_multicast"
    _reuse_tx_message = True

    def _open(self, cfg: CanConfig, channel: str) -> can.BusABC:
        if not netns.in_private_netns():
            raise UnsafeNetworkError(
                f"refusing udp_multicast on {channel}: this process is in the host network namespace, "
                "so multicast would reach the real network; enter a private one first "
                "(hal.netns.enter_private_netns(), as root) or use the virtual interface")
        groups = id_groups(channel)  # a clear error for a channel with no room for the id groups
        # Every datagram carries this bus's tag in its channel field, so own frames can be dropped.
        self._tx_channel = f"{channel}#{os.getpid()}.{next(_TAGS)}"
        bus = can.Bus(interface="udp_multicast", channel=channel, receive_own_messages=False, **cfg.options)
        try:
            self._sock = GroupSocket(bus.fileno(), channel, groups)
            self._sock.join(range(STANDARD_IDS))
        except BaseException:
            if hasattr(self, "_sock"):
                self._sock.close()
            bus.shutdown()
            raise
        return bus

    def _transmit(self, frame: Frame) -> None:
        if frame.is_extended_id or frame.is_error_frame:
            self._bus.send(self._message(frame))  # python-can's own path, to the channel's group
        else:
            self._sock.sendto(encode_datagram(frame, self._tx_channel), self._sock.address(frame.arbitration_id))

    def _encode_tx(self, frame: Frame) -> Any:
        if frame.is_extended_id or frame.is_error_frame:
            return frame
        return encode_datagram(frame, self._tx_channel), self._sock.address(frame.arbitration_id)

    def _transmit_encoded(self, wire: Any) -> None:
        if isinstance(wire, Frame):
            self._transmit(wire)
        else:
            self._sock.sendto(*wire)

    def _receive(self, timeout_s: float | None) -> Frame | None:
        try:
            got = self._sock.recv(timeout_s)
        except BadDatagram as exc:
            raise Dropped(str(exc)) from None
        if got is None:
            return None
        try:
            frame, tag = decode_datagram(got[0], got[1], self.channel)
        except MalformedDatagram as exc:
            raise Dropped(str(exc)) from None
        if frame is None or tag == self._tx_channel:
            raise Dropped()  # CAN FD, or this bus's own frame
        return frame

    def _apply_filters(self, pairs: tuple[tuple[int, int], ...]) -> bool:
        self._bus.set_filters(None)
        if not pairs:
            self._sock.join(range(STANDARD_IDS))
        else:
            self._sock.join([a for a in range(STANDARD_IDS) if any(a & m == i for i, m in pairs)])
        return True

    def _close_interface(self) -> None:
        self._sock.close()
        self._bus.shutdown()
