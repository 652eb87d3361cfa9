"""The multicast group of each standard CAN id on ``udp_multicast``: ``channel + 1 + id``.

A frame travels on the group of its id, so a socket joins only the groups of the ids its filters
pass and the kernel drops the rest, as SocketCAN's ``CAN_RAW_FILTER`` does
(:mod:`hal.backends.udp_multicast`).
"""
from __future__ import annotations

import ipaddress

from base.errors import BusError

#: Standard (11-bit) CAN ids; each has its own group.
STANDARD_IDS = 0x800
_LAST_MULTICAST = int(ipaddress.IPv4Address("239.255.255.255"))


def group_base(channel: str) -> int:
    """The channel's group as an int, checked to leave room for the :data:`STANDARD_IDS` groups after it.

    Raises
    ------
    BusError
        ``channel`` is not an IPv4 multicast group with room for 2048 groups after it.
    """
    try:
        base = ipaddress.IPv4Address(channel)
    except ValueError as exc:
        raise BusError(f"udp_multicast channel {channel!r} is not an IPv4 multicast group") from exc
    if not base.is_multicast or int(base) + STANDARD_IDS > _LAST_MULTICAST:
        raise BusError(f"udp_multicast channel {channel}: the {STANDARD_IDS} groups after it (one per CAN id) "
                       "must be multicast too; use a group in 224.0.0.0 .. 239.255.247.255, e.g. 239.74.163.2")
    return int(base)


def id_group(channel: str, arbitration_id: int) -> str:
    """The multicast group a standard-id frame travels on over ``udp_multicast``: ``channel + 1 + id``.

    Raises
    ------
    BusError
        As :func:`group_base`.
    """
    return str(ipaddress.IPv4Address(group_base(channel) + 1 + arbitration_id))


def id_groups(channel: str) -> list[str]:
    """The group of every standard id, in id order (raises as :func:`group_base`)."""
    base = group_base(channel)
    return [str(ipaddress.IPv4Address(base + 1 + i)) for i in range(STANDARD_IDS)]
