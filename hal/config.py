"""The ``can:`` config block (:class:`CanConfig`) and the ``interface: auto`` pick (:func:`resolve_auto`)."""
from __future__ import annotations

import pathlib
import socket
from dataclasses import dataclass, field
from typing import Any, Mapping

from base.errors import ConfigError
from hal import netns
from hal.backends import DEFAULT_CHANNELS

SYS_CLASS_NET = pathlib.Path("/sys/class/net")


@dataclass
class CanConfig:
    """The ``can:`` config block.

    Parameters
    ----------
    interface : str
        ``auto``, ``socketcan``, ``udp_multicast``, ``virtual`` or any python-can interface name.
    channel : str or None
        Interface channel (``vcan0``, ``can0``, a multicast group, a virtual
        channel name); None takes :data:`DEFAULT_CHANNELS`.
    bitrate : int or None
        Bit rate, bit/s. For ``socketcan`` it is checked, not set (use ``ip link``).
    options : dict
        Extra keyword arguments for ``can.Bus``.
    """

    interface: str = "auto"
    channel: str | None = None
    bitrate: int | None = None
    options: dict[str, Any] = field(default_factory=dict)

    @classmethod
    def from_mapping(cls, data: Mapping[str, Any] | None, path: str = "<config>") -> "CanConfig":
        """Build from a parsed ``can:`` block, raising ConfigError with the offending field."""
        if data is None:
            return cls()
        if not isinstance(data, Mapping):
            raise ConfigError(path, "can", "a mapping", data)
        unknown = set(data) - {"interface", "channel", "bitrate", "options"}
        if unknown:
            raise ConfigError(path, f"can.{sorted(unknown)[0]}", "one of interface, channel, bitrate, options")
        iface = data.get("interface", "auto")
        if not isinstance(iface, str) or not iface:
            raise ConfigError(path, "can.interface", "a python-can interface name or 'auto'", iface)
        channel = data.get("channel")
        if channel is not None and not isinstance(channel, (str, int)):
            raise ConfigError(path, "can.channel", "a string", channel)
        bitrate = data.get("bitrate")
        if bitrate is not None and (isinstance(bitrate, bool) or not isinstance(bitrate, int) or bitrate <= 0):
            raise ConfigError(path, "can.bitrate", "a positive integer (bit/s)", bitrate)
        options = data.get("options", {}) or {}
        if not isinstance(options, Mapping):
            raise ConfigError(path, "can.options", "a mapping", options)
        return cls(iface, None if channel is None else str(channel), bitrate, dict(options))

    @classmethod
    def resolve(cls, data: Mapping[str, Any] | None, path: str = "<config>", bus_arg: str | None = None) -> "CanConfig":
        """``--bus INTERFACE[:CHANNEL]`` when given, else the config's ``can:`` block (:meth:`from_mapping`)."""
        if bus_arg:
            iface, _, chan = bus_arg.partition(":")
            return cls(iface, chan or None, None, {})
        return cls.from_mapping(data, path)


def vcan0_available(name: str = "vcan0") -> bool:
    """True when ``/sys/class/net/<name>`` exists and the interface is in this process's network namespace."""
    if not (SYS_CLASS_NET / name).exists():
        return False
    try:
        socket.if_nametoindex(name)
    except OSError:
        return False
    return True


def resolve_auto(cfg: CanConfig | None = None) -> tuple[str, str, str]:
    """Pick an interface for ``interface: auto``.

    1. ``socketcan`` on ``vcan0`` when ``/sys/class/net/vcan0`` exists (and is in this
       process's network namespace);
    2. else ``udp_multicast`` when this process is in a private network
       namespace, or one can be made (the caller must then enter it with
       :func:`hal.netns.enter_private_netns` before opening, and before
       starting the processes that share the bus): as root, or, for any
       user, in a private user namespace where the kernel allows one (the
       caller re-runs itself with :func:`hal.netns.reexec_in_user_netns`);
    3. else ``virtual`` (all nodes in one process).

    Parameters
    ----------
    cfg : CanConfig, optional
        Its ``channel``, when set, is used for the picked interface.

    Returns
    -------
    tuple of str
        ``(interface, channel, reason)``.
    """
    chan = cfg.channel if cfg is not None else None
    if vcan0_available():
        return "socketcan", chan or "vcan0", "socketcan: /sys/class/net/vcan0 exists"
    if netns.in_private_netns():
        return ("udp_multicast", chan or DEFAULT_CHANNELS["udp_multicast"],
                "udp_multicast: no vcan0; this process is in a private network namespace")
    why_not = netns.netns_unavailable_reason()
    if why_not is None:
        return ("udp_multicast", chan or DEFAULT_CHANNELS["udp_multicast"],
                "udp_multicast: no vcan0, and a private network namespace can be made")
    why_not_user = netns.userns_unavailable_reason()
    if why_not_user is None:
        return ("udp_multicast", chan or DEFAULT_CHANNELS["udp_multicast"],
                "udp_multicast: no vcan0 and not root, but a private user and network namespace can be made")
    return ("virtual", chan or DEFAULT_CHANNELS["virtual"],
            f"virtual: no vcan0 and no private network namespace ({why_not}; {why_not_user}); "
            "all nodes must share one process")
