"""Our own I/O on python-can's ``udp_multicast`` socket: the udp_multicast backend's one workaround.

python-can's public API sends every frame to the bus's one group and receives it through several
layers (``select``, ``recvmsg``, ``unpack_message``, ``can.Message(check=True)``, ``BusABC.recv``).
Two targets need more (docs/benchmarks.md): kernel filtering, for the lockstep speed (a firmware
wakes only for its own car's frames), needs a group per CAN id (:mod:`hal.idgroups`); and the CPU
a frame costs the process it wakes (``bench/bench_hal.py``'s ping-pong) falls when the datagram
goes straight to a :class:`Frame` (:mod:`hal.datagram`).

So :class:`GroupSocket` works on the socket behind the bus's public ``fileno()``, through a
duplicate descriptor: it sets socket options (group memberships, ``IP_MULTICAST_ALL``, receive
buffer, ``SO_TIMESTAMPNS``) and sends and receives python-can's own datagrams on it. It relies on
that socket being an IPv4 UDP socket bound to the bus's port, and checks so when it opens;
``tests/test_groupsocket.py`` fails when python-can's bus stops being what this module needs.
"""
from __future__ import annotations

import errno
import os
import select
import socket
import struct
from collections.abc import Iterable

from base.errors import BusError
from hal import netns
from hal.backends.rcvbuf import grow_receive_buffer
from hal.idgroups import STANDARD_IDS

IP_MULTICAST_ALL = getattr(socket, "IP_MULTICAST_ALL", 49)  # Linux; Python < 3.12 lacks the name
SO_TIMESTAMPNS = getattr(socket, "SO_TIMESTAMPNS", 35)     # Linux
MAX_DATAGRAM = 4096                                        # python-can's own receive size, bytes
_TIMESPEC = struct.Struct("@ll")                           # struct timespec: s, ns
_ANCILLARY = socket.CMSG_SPACE(_TIMESPEC.size)


class BadDatagram(ValueError):
    """A datagram received without a kernel timestamp, or cut short (the message says which)."""


class GroupSocket:
    """A duplicate of python-can's udp_multicast socket, with one multicast group per standard CAN id.

    Parameters
    ----------
    fileno : int
        The python-can bus's ``fileno()``; the socket is duplicated, so closing this object leaves
        python-can's descriptor open.
    channel : str
        The bus's channel (for messages).
    groups : list of str
        The group of each standard id, in id order (:func:`hal.idgroups.id_groups`).

    Raises
    ------
    BusError
        The descriptor is no IPv4 UDP socket bound to a port.
    """

    def __init__(self, fileno: int, channel: str, groups: list[str]) -> None:
        sock = socket.socket(fileno=os.dup(fileno))
        try:
            port = sock.getsockname()[1] if sock.family == socket.AF_INET else 0
            if sock.type != socket.SOCK_DGRAM or not port:
                raise BusError(f"udp_multicast {channel}: python-can's bus socket (fileno()) is {sock!r}, not an "
                               "IPv4 UDP socket bound to a port (python-can.interfaces.udp_multicast changed?)")
            sock.setsockopt(socket.SOL_SOCKET, SO_TIMESTAMPNS, 1)
            grow_receive_buffer(sock)
            # Receive only the groups this socket joined (Linux's default also delivers any group another
            # socket of the namespace joined on the same port, which would undo the filtering).
            sock.setsockopt(socket.IPPROTO_IP, IP_MULTICAST_ALL, 0)
        except BaseException:
            sock.close()
            raise
        self.channel = channel
        self._sock = sock
        self._rlist = (sock,)
        self._dest = [(g, port) for g in groups]
        self._mreq = [socket.inet_aton(g) + bytes(4) for g in groups]  # ip_mreq, INADDR_ANY
        self._joined: set[int] = set()

    @property
    def port(self) -> int:
        """The UDP port the socket is bound to."""
        return self._dest[0][1]

    def join(self, ids: Iterable[int]) -> None:
        """Make the socket's memberships exactly the groups of ``ids``.

        Raises
        ------
        BusError
            A group cannot be joined (the message says the sysctl that raises the limit).
        """
        want = set(ids)
        for i in sorted(self._joined - want):
            self._sock.setsockopt(socket.IPPROTO_IP, socket.IP_DROP_MEMBERSHIP, self._mreq[i])
            self._joined.discard(i)
        # For each datagram the kernel walks a socket's memberships newest first (a list): join the
        # highest ids first, so the low ones (cars 1..9 are 0x020..0x13f) are found in a few steps.
        for i in sorted(want - self._joined, reverse=True):
            try:
                self._sock.setsockopt(socket.IPPROTO_IP, socket.IP_ADD_MEMBERSHIP, self._mreq[i])
            except OSError as exc:
                if exc.errno != errno.ENOBUFS or not netns.raise_membership_limit():
                    raise self._join_error(i, len(want), exc) from exc
                try:  # the namespace's limit was raised: once more
                    self._sock.setsockopt(socket.IPPROTO_IP, socket.IP_ADD_MEMBERSHIP, self._mreq[i])
                except OSError as again:
                    raise self._join_error(i, len(want), again) from again
            self._joined.add(i)

    def _join_error(self, arb: int, wanted: int, exc: OSError) -> BusError:
        return BusError(f"udp_multicast {self.channel}: cannot join group {self._dest[arb][0]} (CAN id 0x{arb:03x}), "
                        f"membership {len(self._joined) + 1} of {wanted}: {exc}. A socket receiving all ids joins "
                        f"{STANDARD_IDS} groups: as root in this namespace run "
                        f"'sysctl -w net.ipv4.igmp_max_memberships={netns.MEMBERSHIPS_WANTED}'")

    def address(self, arbitration_id: int) -> tuple[str, int]:
        """Where a standard-id frame goes: its id's group and the port."""
        return self._dest[arbitration_id]

    def sendto(self, datagram: bytes, address: tuple[str, int]) -> None:
        """Send one datagram (raises OSError as the socket does)."""
        self._sock.sendto(datagram, address)

    def recv(self, timeout_s: float | None) -> tuple[bytes, float] | None:
        """One datagram and its kernel receive time (epoch s), or None at the timeout.

        Raises
        ------
        BadDatagram
            It came without a timestamp, or longer than :data:`MAX_DATAGRAM`.
        OSError
            The socket failed.
        """
        if not select.select(self._rlist, (), (), timeout_s)[0]:
            return None
        payload, cmsgs, flags, _addr = self._sock.recvmsg(MAX_DATAGRAM, _ANCILLARY)
        if flags & socket.MSG_TRUNC:
            raise BadDatagram(f"longer than {MAX_DATAGRAM} bytes")
        if len(cmsgs) != 1 or cmsgs[0][:2] != (socket.SOL_SOCKET, SO_TIMESTAMPNS):
            raise BadDatagram("no kernel receive timestamp")
        sec, nsec = _TIMESPEC.unpack(cmsgs[0][2])
        return payload, sec + nsec * 1e-9

    def close(self) -> None:
        """Close the duplicate descriptor (python-can's own stays open until its shutdown)."""
        self._sock.close()
