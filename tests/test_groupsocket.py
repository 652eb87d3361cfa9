"""hal.backends.groupsocket against python-can's own udp_multicast bus: what the workaround relies on.

These fail when python-can's ``udp_multicast`` bus stops being what :class:`GroupSocket` needs: a
public ``fileno()`` of an IPv4 UDP socket bound to the configured port, in the channel's group,
receiving with ``SO_TIMESTAMPNS``; and when the group memberships set on the duplicate stop
acting on python-can's own socket.
"""
from __future__ import annotations

import os
import socket
import time

import can
import pytest

from base.errors import BusError
from hal.backends.groupsocket import SO_TIMESTAMPNS, GroupSocket
from hal.datagram import decode_datagram, encode_datagram
from hal.frames import Frame
from hal.idgroups import id_group, id_groups

CHANNEL = "239.74.163.2"

pytestmark = pytest.mark.netns


@pytest.fixture
def pcan_bus(private_netns):
    port = 45100 + os.getpid() % 800
    bus = can.Bus(interface="udp_multicast", channel=CHANNEL, port=port, receive_own_messages=False)
    yield bus, port
    bus.shutdown()


def test_python_cans_socket_is_an_ipv4_udp_socket_on_its_port_with_timestamps(pcan_bus) -> None:
    bus, port = pcan_bus
    with socket.socket(fileno=os.dup(bus.fileno())) as sock:
        assert (sock.family, sock.type) == (socket.AF_INET, socket.SOCK_DGRAM)
        assert sock.getsockname() == ("0.0.0.0", port)
        assert sock.getsockopt(socket.SOL_SOCKET, SO_TIMESTAMPNS) == 1


def test_memberships_of_the_duplicate_act_on_python_cans_socket(pcan_bus) -> None:
    """A group joined through GroupSocket delivers to python-can's own recv (one socket, two descriptors);
    GroupSocket reads python-can's datagrams with the kernel's timestamp; closing it leaves python-can's open."""
    bus, port = pcan_bus
    gs = GroupSocket(bus.fileno(), CHANNEL, id_groups(CHANNEL))
    assert gs.port == port and gs.address(0x21) == (id_group(CHANNEL, 0x21), port)
    gs.join([0x21])
    with socket.socket(socket.AF_INET, socket.SOCK_DGRAM) as raw:
        raw.setsockopt(socket.IPPROTO_IP, socket.IP_MULTICAST_TTL, 1)
        raw.sendto(encode_datagram(Frame(0x21, b"\x01"), "peer"), gs.address(0x21))
        raw.sendto(encode_datagram(Frame(0x22, b"\x02"), "peer"), gs.address(0x22))  # a group not joined
        msg = bus.recv(2.0)
        assert msg is not None and (msg.arbitration_id, bytes(msg.data)) == (0x21, b"\x01")
        assert bus.recv(0.2) is None
        t0 = time.time()
        raw.sendto(encode_datagram(Frame(0x21, b"\x03"), "peer"), gs.address(0x21))
        got = gs.recv(2.0)
    assert got is not None
    frame, tag = decode_datagram(got[0], got[1], CHANNEL)
    assert (frame.arbitration_id, frame.data, tag) == (0x21, b"\x03", "peer")
    assert t0 - 0.01 <= frame.timestamp_s <= time.time()
    gs.close()
    bus.send(can.Message(arbitration_id=0x1ABCDE, data=b"", is_extended_id=True))  # python-can's fd still open


def test_a_descriptor_that_is_no_udp_socket_is_refused_clearly() -> None:
    a, b = socket.socketpair()
    try:
        with pytest.raises(BusError, match="not an IPv4 UDP socket"):
            GroupSocket(a.fileno(), CHANNEL, id_groups(CHANNEL))
    finally:
        a.close()
        b.close()
