"""A larger kernel receive buffer for the sockets under python-can's buses."""
from __future__ import annotations

import os
import socket

#: Kernel receive buffer asked for on udp_multicast and socketcan sockets [bytes]. The default (about
#: 200 kB: a few hundred frames with their kernel overhead) overflows when a busy reader (the
#: recorder) falls behind a lockstep burst; the lost frames then show as counter gaps.
RCVBUF_BYTES = 16 * 1024 * 1024
_SO_RCVBUFFORCE = getattr(socket, "SO_RCVBUFFORCE", 33)  # Linux


def grow_receive_buffer(sock: socket.socket) -> None:
    """Enlarge a socket's receive buffer (SO_RCVBUFFORCE as root, else SO_RCVBUF up to rmem_max)."""
    for opt in (_SO_RCVBUFFORCE, socket.SO_RCVBUF):
        try:
            sock.setsockopt(socket.SOL_SOCKET, opt, RCVBUF_BYTES)
            return
        except OSError:
            continue


def grow_receive_buffer_of(fileno: int) -> None:
    """:func:`grow_receive_buffer` on the socket behind a bus's public ``fileno()`` (through a duplicate)."""
    with socket.socket(fileno=os.dup(fileno)) as sock:
        grow_receive_buffer(sock)
