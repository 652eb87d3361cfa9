"""Private network namespaces, so multicast never reaches the real network.

python-can's ``udp_multicast`` sends to a multicast group on whatever
interface the routing table picks. On the host that is the real network, so
this project only runs it inside a network namespace it made itself, with
loopback up and ``224.0.0.0/4`` routed to ``lo``.

Two ways to get one:

- as root, :func:`enter_private_netns` moves the *calling process* (its main
  thread and every thread and child it starts afterwards) into a fresh
  namespace. Call it before any thread is started;
- as any user, where the kernel allows unprivileged user namespaces,
  :func:`reexec_in_user_netns` replaces the process by the same command run
  under ``unshare --user --map-root-user --net`` (a user namespace in which it
  is root, and a network namespace owned by it); there the command calls
  :func:`enter_private_netns`, which then only sets up loopback. The kernel
  lets only a single-threaded process ``unshare(CLONE_NEWUSER)``, which a
  command past its imports need not be (numpy's BLAS pool where
  ``OPENBLAS_NUM_THREADS`` allows one), hence the re-exec. Root in a user namespace is no root on the host: it
  cannot raise a scheduling priority (see :func:`base.realtime.set_realtime_priority`).
"""
from __future__ import annotations

import ctypes
import os
import pathlib
import shutil
import subprocess
import sys
from typing import NoReturn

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


USERNS_MARKER = "DUALBEACON_USERNS_FROM"
"""Environment variable holding the inode of the network namespace a command left when
:func:`reexec_in_user_netns` re-ran it in a user namespace (unset otherwise)."""

#: Sysctls some distributions use to forbid unprivileged user namespaces: path, the value that
#: forbids them (None: any value <= 0), and whose setting it is.
USERNS_SYSCTLS = (
    ("/proc/sys/kernel/apparmor_restrict_unprivileged_userns", 1, "Ubuntu's AppArmor restriction"),
    ("/proc/sys/kernel/unprivileged_userns_clone", 0, "Debian's switch"),
    ("/proc/sys/user/max_user_namespaces", None, "the per-user limit"),
)


def _sysctl_name(path: str) -> str:
    return path.removeprefix("/proc/sys/").replace("/", ".")


def forbidding_sysctls() -> list[str]:
    """``name = value (whose)`` for each of :data:`USERNS_SYSCTLS` set to forbid user namespaces."""
    out = []
    for path, forbids, whose in USERNS_SYSCTLS:
        try:
            value = int(pathlib.Path(path).read_text())
        except (OSError, ValueError):
            continue
        if (value <= 0) if forbids is None else (value == forbids):
            out.append(f"{_sysctl_name(path)} = {value} ({whose})")
    return out


_USERNS_REASON: list[str | None] = []


def userns_unavailable_reason() -> str | None:
    """Why an unprivileged user + network namespace with loopback multicast cannot be made here, or None.

    Decided by trying: ``unshare --user --map-root-user --net`` running ``ip link set lo up`` and
    ``ip route add 224.0.0.0/4 dev lo`` (so a kernel that makes the namespace but then refuses its
    root the network set-up, as Ubuntu's AppArmor restriction does, counts as refusing). Probed once
    per process (a few ms). The reason names the sysctls that forbid it, where one does.
    """
    if _USERNS_REASON:
        return _USERNS_REASON[0]
    reason: str | None = None
    missing = [cmd for cmd in ("unshare", "ip") if shutil.which(cmd) is None]
    if missing:
        reason = f"the {' and '.join(repr(m) for m in missing)} command(s) are missing (util-linux, iproute2)"
    else:
        script = f"ip link set lo up && ip route add {MULTICAST_ROUTE} dev lo"
        try:
            r = subprocess.run(["unshare", "--user", "--map-root-user", "--net", "sh", "-c", script],
                               capture_output=True, text=True, timeout=10)
            failed = r.returncode != 0
            said = (r.stderr or r.stdout).strip().splitlines()
            detail = said[-1] if said else f"exit code {r.returncode}"
        except (OSError, subprocess.TimeoutExpired) as exc:
            failed, detail = True, str(exc)
        if failed:
            sysctls = forbidding_sysctls()
            reason = f"the kernel refused an unprivileged user namespace ({detail})" + \
                (f"; forbidden by {', '.join(sysctls)}" if sysctls else "")
    _USERNS_REASON.append(reason)
    return reason


def in_user_netns() -> bool:
    """True in a command :func:`reexec_in_user_netns` re-ran, once it is in a namespace other than the one it left."""
    left, own = os.environ.get(USERNS_MARKER), _ns_inode("self")
    return left is not None and own is not None and str(own) != left


def reexec_in_user_netns(argv: list[str]) -> NoReturn:
    """Replace this process by ``argv`` run in a new user namespace (as its root) and network namespace.

    The command must call :func:`enter_private_netns` before it opens a socket or starts a thread
    (it then finds itself in the new namespace and sets up loopback multicast). The environment,
    working directory and open standard streams carry over.

    Parameters
    ----------
    argv : list of str
        The command line (``argv[0]`` an executable path or a name on ``PATH``).

    Raises
    ------
    EnvironmentUnavailable
        This command already was re-run this way (the namespace did not take), or the kernel refuses
        one (:func:`userns_unavailable_reason`), or ``unshare`` cannot be executed.
    """
    if os.environ.get(USERNS_MARKER) is not None:
        raise EnvironmentUnavailable("re-run in a user namespace, but still in the namespace it left "
                                     f"({USERNS_MARKER}={os.environ[USERNS_MARKER]})")
    reason = userns_unavailable_reason()
    if reason:
        raise EnvironmentUnavailable(f"cannot make a private user and network namespace: {reason}")
    os.environ[USERNS_MARKER] = str(_ns_inode("self"))
    sys.stdout.flush()
    sys.stderr.flush()
    try:
        os.execvp("unshare", ["unshare", "--user", "--map-root-user", "--net", "--", *argv])
    except OSError as exc:
        del os.environ[USERNS_MARKER]
        raise EnvironmentUnavailable(f"cannot run unshare: {exc.strerror or exc}") from exc


def no_shared_bus_message(netns_reason: str | None, userns_reason: str | None) -> str:
    """The end of the error for a machine with no bus separate processes can share: the three ways to get one.

    Parameters
    ----------
    netns_reason, userns_reason : str or None
        Why a private network namespace (root) and a private user namespace (unprivileged) cannot be
        made; None where it can.
    """
    possible = "possible here: `--bus auto` makes it"
    return ("any one of these gives a bus they can share: "
            "(1) vcan0: `sudo .venv/bin/dualbeacon vcan up` (docs/vcan.md); "
            f"(2) run as root, for a private network namespace ({netns_reason or possible}); "
            f"(3) allow unprivileged user namespaces ({userns_reason or possible}): "
            "`sudo sysctl kernel.apparmor_restrict_unprivileged_userns=0` (Ubuntu), "
            "`sudo sysctl kernel.unprivileged_userns_clone=1` (Debian), "
            "`sudo sysctl user.max_user_namespaces=15000` (where it is 0). "
            "`dualbeacon sim` runs everything in one process without any of them")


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
    if in_user_netns():
        own = _ns_inode("self")
        os.environ[ENV_MARKER] = str(own)   # the host's namespace may be unreadable from here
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
