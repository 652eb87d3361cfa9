"""The firmware under a watchdog supervisor, as systemd runs it (``Type=notify``, ``WatchdogSec=``).

The test is the supervisor: it listens on a ``NOTIFY_SOCKET`` (a datagram socket, with the sender's
credentials, as systemd reads them), starts the firmware beside a real plant with ``WATCHDOG_USEC``,
sees READY=1 and the control loop's WATCHDOG=1 pings, hangs the loop with SIGSTOP, and when the pings
stop for longer than the watchdog period does what systemd does: SIGABRT (with SIGCONT), then a restart.
The restarted firmware says READY=1 and pings again, and STOPPING=1 when it is stopped.
"""
from __future__ import annotations

import os
import signal
import socket
import struct
import tempfile
import time

import pytest

from firmware_py.sdnotify import Notifier
from tests.sitl_helpers import Fleet, bus_channel, one_car

pytestmark = [pytest.mark.netns, pytest.mark.timeout(240), pytest.mark.usefixtures("private_netns")]

WATCHDOG_S = 1.0


class Supervisor:
    """systemd's end of the notify socket: every datagram with the sending process's pid."""

    def __init__(self) -> None:
        self.dir = tempfile.mkdtemp(prefix="sdn")   # short: a socket path is at most 107 bytes
        self.path = os.path.join(self.dir, "notify")
        self.sock = socket.socket(socket.AF_UNIX, socket.SOCK_DGRAM)
        self.sock.bind(self.path)
        self.sock.setsockopt(socket.SOL_SOCKET, socket.SO_PASSCRED, 1)
        self.got: list[tuple[float, int, str]] = []

    def poll(self, timeout_s: float) -> None:
        self.sock.settimeout(timeout_s)
        try:
            data, anc, _, _ = self.sock.recvmsg(4096, socket.CMSG_SPACE(12))
        except TimeoutError:
            return
        pid = -1
        for level, kind, raw in anc:
            if level == socket.SOL_SOCKET and kind == socket.SCM_CREDENTIALS:
                pid = struct.unpack("iII", raw[:12])[0]
        for line in data.decode().splitlines():
            self.got.append((time.monotonic(), pid, line))

    def wait(self, pid: int, line: str, timeout_s: float, after: float = 0.0) -> float | None:
        end = time.monotonic() + timeout_s
        while time.monotonic() < end:
            hit = [t for t, p, ln in self.got if p == pid and ln == line and t >= after]
            if hit:
                return hit[0]
            self.poll(0.1)
        return None

    def last_ping(self, pid: int) -> float:
        return max((t for t, p, ln in self.got if p == pid and ln == "WATCHDOG=1"), default=0.0)

    def close(self) -> None:
        self.sock.close()
        os.unlink(self.path)
        os.rmdir(self.dir)


def test_notifier_without_a_socket_does_nothing() -> None:
    n = Notifier({})
    assert not n.enabled and n.watchdog_s is None
    assert not n.ready() and not n.ping() and n.sent == 0


def test_notifier_pings_at_a_quarter_of_the_watchdog_period() -> None:
    sup = Supervisor()
    try:
        n = Notifier({"NOTIFY_SOCKET": sup.path, "WATCHDOG_USEC": "400000", "WATCHDOG_PID": str(os.getpid())})
        assert n.watchdog_s == pytest.approx(0.4)
        sent = [n.ping(now_s=t * 0.01) for t in range(100)]   # 1 s of 10 ms cycles
        assert sum(sent) == 10, sum(sent)                     # every 0.1 s
        sup.poll(1.0)
        assert sup.got[0][1:] == (os.getpid(), "WATCHDOG=1")
        # another process's watchdog (WATCHDOG_PID not ours) is not this one's to ping
        assert Notifier({"NOTIFY_SOCKET": sup.path, "WATCHDOG_USEC": "400000", "WATCHDOG_PID": "1"}).watchdog_s is None
    finally:
        sup.close()


def test_a_hung_control_loop_stops_the_pings_and_the_supervisor_restarts_it(tmp_path) -> None:
    sup = Supervisor()
    fleet = Fleet(one_car(tmp_path, "sdwatchdog", duration=90.0), tmp_path / "out", bus_channel())
    fleet.env.update(NOTIFY_SOCKET=sup.path, WATCHDOG_USEC=str(int(WATCHDOG_S * 1e6)))
    try:
        fleet.start()
        pid = fleet.pid("firmware-A")
        ready = sup.wait(pid, "READY=1", 90.0)
        assert ready is not None, fleet.by_name["firmware-A"].tail(30)
        assert sup.wait(pid, "WATCHDOG=1", 5.0, after=ready) is not None
        t0 = time.monotonic()
        while time.monotonic() < t0 + 2.0:
            sup.poll(0.1)
        pings = [t for t, p, ln in sup.got if p == pid and ln == "WATCHDOG=1" and t > t0]
        assert len(pings) >= 4, len(pings)   # ~8 in 2 s at a quarter of 1 s

        os.kill(pid, signal.SIGSTOP)          # the loop hangs
        hung = time.monotonic()
        while time.monotonic() - sup.last_ping(pid) <= WATCHDOG_S:
            sup.poll(0.05)
        silent = time.monotonic() - hung
        assert silent < WATCHDOG_S + 1.0, silent
        late = [t for t, p, ln in sup.got if p == pid and ln == "WATCHDOG=1" and t > hung + 0.05]
        assert not late, "a stopped loop pinged"
        os.kill(pid, signal.SIGABRT)          # systemd's watchdog action, then SIGCONT so it is delivered
        os.kill(pid, signal.SIGCONT)
        assert fleet.wait_exit("firmware-A", 30.0) == -signal.SIGABRT

        fleet.restart("firmware-A")           # Restart=on-failure
        pid2 = fleet.pid("firmware-A")
        assert pid2 != pid
        ready2 = sup.wait(pid2, "READY=1", 90.0)
        assert ready2 is not None, fleet.by_name["firmware-A"].tail(30)
        assert sup.wait(pid2, "WATCHDOG=1", 5.0, after=ready2) is not None
        os.kill(pid2, signal.SIGTERM)         # systemctl stop: it says so, then exits cleanly
        assert sup.wait(pid2, "STOPPING=1", 30.0, after=ready2) is not None
        assert fleet.wait_exit("firmware-A", 30.0) == 0
    finally:
        fleet.kill_all()
        sup.close()
