"""Private network namespaces, so multicast never reaches the real network.

python-can's ``udp_multicast`` sends to a multicast group on whatever
interface the routing table picks. On the host that is the real network, so
this project only runs it inside a network namespace it made itself, with
loopback up and ``224.0.0.0/4`` routed to ``lo``.

:func:`enter_private_netns` moves the *calling process* (its main thread and
every thread and child it starts afterwards) into a fresh namespace. Call it
before any thread is started.
"""
from __future__ import annotations

import ctypes
import os
import pathlib
import shutil
import subprocess

from base.errors import EnvironmentUnavailable

CLONE_NEWNET = 0x40000000
MULTICAST_ROUTE = "224.0.0.0/4"


def _ns_inode(pid: str) -> int | None:
    try:
        return os.stat(f"/proc/{pid}/ns/net").st_ino
    except OSError:
        return None


ENV_MARKER = "DUALBEACON_PRIVATE_NETNS"
"""Environment variable holding the inode of the namespace :func:`enter_private_netns` made
(children inherit it together with the namespace)."""


def _only_loopback() -> bool:
    """True when every network interface this process can see is a loopback one."""
    import socket

    try:
        names = [name for _, name in socket.if_nameindex()]
    except OSError:
        return False
    return bool(names) and all(name == "lo" for name in names)


def in_private_netns() -> bool:
    """True when this process is not in the host's (pid 1's) network namespace.

    Decided, in order, by: comparing this process's namespace with pid 1's
    (when ``/proc/1/ns/net`` is readable); else the marker
    :data:`ENV_MARKER` left by :func:`enter_private_netns` matching this
    process's namespace; else the namespace having no interface but ``lo``
    (so nothing sent in it can reach a network).

    Returns
    -------
    bool
        False on the host network, or when it cannot be told (then assume the host).
    """
    own, init = _ns_inode("self"), _ns_inode("1")
    if own is None:
        return False
    if init is not None:
        return own != init
    if os.environ.get(ENV_MARKER) == str(own):
        return True
    return _only_loopback()


def netns_unavailable_reason() -> str | None:
    """Why a private namespace cannot be made here, or None when it can."""
    if os.geteuid() != 0:
        return "making a network namespace needs root (unshare(CLONE_NEWNET))"
    if shutil.which("ip") is None:
        return "the 'ip' command (iproute2) is missing"
    return None


def enter_private_netns() -> None:
    """Move this process into a new network namespace with loopback multicast.

    Raises
    ------
    EnvironmentUnavailable
        When not root, ``ip`` is missing, or the kernel refuses.
    """
    if in_private_netns():
        setup_loopback_multicast()
        return
    reason = netns_unavailable_reason()
    if reason:
        raise EnvironmentUnavailable(f"cannot make a private network namespace: {reason}")
    libc = ctypes.CDLL(None, use_errno=True)
    if libc.unshare(CLONE_NEWNET) != 0:
        err = ctypes.get_errno()
        raise EnvironmentUnavailable(f"unshare(CLONE_NEWNET) failed: {os.strerror(err)}")
    own = _ns_inode("self")
    if own is not None:
        os.environ[ENV_MARKER] = str(own)
    setup_loopback_multicast()


IGMP_MAX_MEMBERSHIPS = pathlib.Path("/proc/sys/net/ipv4/igmp_max_memberships")
#: Multicast memberships per socket asked for in a private namespace (the kernel's default is 20;
#: a ``udp_multicast`` socket receiving every CAN id joins 2049 groups, see :mod:`hal.bus`).
MEMBERSHIPS_WANTED = 4096


def raise_membership_limit(wanted: int = MEMBERSHIPS_WANTED) -> bool:
    """Raise this network namespace's ``net.ipv4.igmp_max_memberships`` to ``wanted``; True when it is there.

    The sysctl is per namespace; root in a private one may write it. Call it only there.
    """
    try:
        if int(IGMP_MAX_MEMBERSHIPS.read_text()) >= wanted:
            return True
        IGMP_MAX_MEMBERSHIPS.write_text(str(wanted))
        return True
    except (OSError, ValueError):
        return False


def setup_loopback_multicast() -> None:
    """Bring ``lo`` up, route multicast to it and allow a socket enough memberships (idempotent)."""
    raise_membership_limit()
    subprocess.run(["ip", "link", "set", "lo", "up"], check=True)
    routes = subprocess.run(["ip", "route", "show", MULTICAST_ROUTE], capture_output=True, text=True).stdout
    if not routes.strip():
        subprocess.run(["ip", "route", "add", MULTICAST_ROUTE, "dev", "lo"], check=True)
    # Loopback must deliver multicast: lo has the MULTICAST flag by default on Linux.
    subprocess.run(["ip", "link", "set", "lo", "multicast", "on"], check=True)
