"""A minimal sd_notify client: readiness, stopping and watchdog pings to systemd (or any supervisor).

systemd passes ``NOTIFY_SOCKET`` (a path, or ``@name`` for the abstract namespace) to a
``Type=notify`` service; the service sends datagrams of ``KEY=VALUE`` lines to it. ``WATCHDOG_USEC``
(with ``WATCHDOG_PID``) says how often systemd expects ``WATCHDOG=1``; a service that stays silent
longer is killed with SIGABRT and, with ``Restart=on-failure``, started again. The firmware pings from
its control loop, so a hung loop stops the pings. Without ``NOTIFY_SOCKET`` every call does nothing.
"""
from __future__ import annotations

import os
import socket
import time
from typing import Mapping


class Notifier:
    """The service's end of the notify socket.

    Parameters
    ----------
    environ : mapping, optional
        Where to read ``NOTIFY_SOCKET``, ``WATCHDOG_USEC`` and ``WATCHDOG_PID`` (default ``os.environ``).

    Attributes
    ----------
    enabled : bool
        A notify socket was given.
    watchdog_s : float or None
        The supervisor's watchdog period [s] (None: no watchdog for this process).
    sent, errors : int
        Datagrams sent; sends that failed (counted, never raised: the control loop must go on).
    """

    def __init__(self, environ: Mapping[str, str] | None = None) -> None:
        env = os.environ if environ is None else environ
        path = env.get("NOTIFY_SOCKET", "")
        self.address = ("\0" + path[1:]) if path.startswith("@") else path
        self.enabled = bool(path)
        usec, pid = env.get("WATCHDOG_USEC", ""), env.get("WATCHDOG_PID", "")
        ours = not pid or pid == str(os.getpid())
        self.watchdog_s = int(usec) * 1e-6 if usec.isdigit() and int(usec) > 0 and ours else None
        self.sent = self.errors = 0
        self._last_ping = -1e9
        self._sock: socket.socket | None = None
        if self.enabled:
            self._sock = socket.socket(socket.AF_UNIX, socket.SOCK_DGRAM | socket.SOCK_CLOEXEC)
            self._sock.setblocking(False)

    def notify(self, state: str) -> bool:
        """Send one datagram of ``KEY=VALUE`` lines, e.g. ``"READY=1\\nSTATUS=balancing"``; False if not sent."""
        if self._sock is None:
            return False
        try:
            self._sock.sendto(state.encode(), self.address)
        except OSError:
            self.errors += 1
            return False
        self.sent += 1
        return True

    def ready(self, status: str = "") -> bool:
        """``READY=1`` (and ``STATUS=``): start-up is done, the control loop runs."""
        return self.notify("READY=1" + (f"\nSTATUS={status}" if status else ""))

    def stopping(self, status: str = "") -> bool:
        """``STOPPING=1``: the service is shutting down on purpose."""
        return self.notify("STOPPING=1" + (f"\nSTATUS={status}" if status else ""))

    def ping(self, now_s: float | None = None) -> bool:
        """``WATCHDOG=1``, at most four times a watchdog period (``now_s``: monotonic clock [s]).

        Call it from the control loop every cycle; it sends only when due, so its cost is one compare.
        """
        if self.watchdog_s is None:
            return False
        t = time.monotonic() if now_s is None else now_s
        if t - self._last_ping < 0.25 * self.watchdog_s:
            return False
        self._last_ping = t
        return self.notify("WATCHDOG=1")

    def close(self) -> None:
        if self._sock is not None:
            self._sock.close()
            self._sock = None
