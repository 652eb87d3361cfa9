"""Three cars on three "hosts": network namespaces joined by veth pairs, Zenoh across.

Host i is namespace ``db<pid>h<i>``; each pair of hosts shares one veth link
with addresses 10.231.<ij>.<i> / 10.231.<ij>.<j> (only inside these
namespaces, which the test makes and deletes). Each host runs one car's
BeaconLink in its own process (undirected triangle: every car hears the
other two), publishing beacons at 50 Hz and reporting its missing ids.

Cutting the 1-2 link (``ip link set ... down``) degrades cars 1 and 2 (each
misses the other) while car 3 still hears both; restoring it recovers them.
The Zenoh stack is the real one (no plant or CAN here: that belongs to the
SITL launcher's own test).
"""
from __future__ import annotations

import json
import os
import shutil
import subprocess
import sys
import textwrap
import threading
import time
from collections.abc import Iterator

import pytest

from tests.netns_mesh import ThreeHostMesh

pytestmark = [pytest.mark.netns, pytest.mark.timeout(60)]

T = 0.05  # beacon period [s]: 20 Hz, so three loaded Python processes on 2 cores keep up
PORT = 7447

CAR = textwrap.dedent("""
    import json, sys, time
    from comms.link import BeaconLink
    from comms.messages import Beacon
    from comms.session import ZenohConfig
    me, listen, connect, hears = sys.argv[1], json.loads(sys.argv[2]), json.loads(sys.argv[3]), json.loads(sys.argv[4])
    link = BeaconLink(ZenohConfig(listen=listen, connect=connect, lease_ms=2000), "netns", me, hears, False,
                      beacon_period_s=%(T)r)
    t, k, last = time.monotonic(), 0, None
    while True:
        link.publish_beacon(Beacon(time.time(), me, k, 0.1 * k, 0.5, 0.1 * k, 0.5))
        k += 1
        snap = link.snapshot(link.now())
        state = (snap.missing, sorted(link.alive_peers()))
        if state != last or k %% 25 == 0:
            print(json.dumps({"missing": snap.missing, "alive": state[1]}), flush=True)
            last = state
        t += %(T)r
        time.sleep(max(0.0, t - time.monotonic()))
""" % {"T": T})


class Hosts(ThreeHostMesh):
    def __init__(self) -> None:
        super().__init__("h", "v", 231)
        self.state: dict[int, dict[str, list[str]]] = {}
        self.lock = threading.Lock()

    def start(self, root: str) -> None:
        env = dict(os.environ, PYTHONPATH=root)
        for i in (1, 2, 3):
            others = [j for j in (1, 2, 3) if j != i]
            listen = [f"tcp/{self.addr(i, j, i)}:{PORT}" for j in others]
            connect = [f"tcp/{self.addr(i, j, j)}:{PORT}" for j in others if j < i]
            hears = [f"car{j}" for j in others]
            p = subprocess.Popen(["ip", "netns", "exec", self.ns[i], sys.executable, "-c", CAR, f"car{i}",
                                  json.dumps(listen), json.dumps(connect), json.dumps(hears)],
                                 stdout=subprocess.PIPE, text=True, env=env)
            self.procs.append(p)
            threading.Thread(target=self._read, args=(i, p), daemon=True).start()

    def _read(self, i: int, p: subprocess.Popen[str]) -> None:
        assert p.stdout is not None
        for line in p.stdout:
            try:
                d = json.loads(line)
            except ValueError:
                continue
            with self.lock:
                self.state[i] = d

    def missing(self) -> dict[int, list[str] | None]:
        with self.lock:
            return {i: (self.state[i]["missing"] if i in self.state else None) for i in (1, 2, 3)}

    def wait(self, expect: dict[int, list[str]], timeout_s: float) -> float | None:
        t0 = time.monotonic()
        while time.monotonic() - t0 < timeout_s:
            if self.missing() == expect:
                return time.monotonic() - t0
            for p in self.procs:
                assert p.poll() is None, f"a car process exited with {p.returncode}"
            time.sleep(0.005)
        return None


@pytest.fixture
def hosts(repo_root: object) -> Iterator[Hosts]:
    if os.geteuid() != 0:
        pytest.skip("needs root to make network namespaces")
    if shutil.which("ip") is None:
        pytest.skip("needs iproute2 (ip)")
    h = Hosts()
    try:
        try:
            h.build()
        except subprocess.CalledProcessError as exc:
            pytest.skip(f"cannot build namespaces/veths here: {exc.stderr.strip()}")
        h.start(str(repo_root))
        yield h
    finally:
        h.close()


def test_cut_link_degrades_both_sides_and_recovers(hosts: Hosts) -> None:
    ok = {1: [], 2: [], 3: []}
    assert hosts.wait(ok, 15.0) is not None, hosts.missing()

    # Cut the 1-2 link on host 1's side.
    hosts.link(1, 2, up=False)
    cut = {1: ["car2"], 2: ["car1"], 3: []}
    dt = hosts.wait(cut, 3.0)
    assert dt is not None, hosts.missing()
    # 3 beacon periods + one report period + process scheduling slack.
    assert dt < 3 * T + 0.25, dt
    time.sleep(0.5)
    assert hosts.wait(cut, 2.0) is not None, hosts.missing()  # stays degraded; car 3 keeps both

    hosts.link(1, 2, up=True)
    back = hosts.wait(ok, 10.0)
    assert back is not None, hosts.missing()
    print(f"degraded {dt * 1e3:.0f} ms after the cut, recovered {back * 1e3:.0f} ms after the restore")


def test_cut_longer_than_lease_drops_presence_and_reconnects(hosts: Hosts) -> None:
    ok = {1: [], 2: [], 3: []}
    assert hosts.wait(ok, 15.0) is not None, hosts.missing()
    hosts.link(1, 2, up=False)
    assert hosts.wait({1: ["car2"], 2: ["car1"], 3: []}, 3.0) is not None, hosts.missing()
    # The lease (2 s here) expires: the session is closed and car 2's token goes from car 1's view.
    t0 = time.monotonic()
    while time.monotonic() - t0 < 6.0:
        with hosts.lock:
            if "car2" not in hosts.state[1]["alive"] and "car1" not in hosts.state[2]["alive"]:
                break
        time.sleep(0.02)
    lease_gone = time.monotonic() - t0
    with hosts.lock:
        assert "car2" not in hosts.state[1]["alive"] and "car3" in hosts.state[1]["alive"], hosts.state
    hosts.link(1, 2, up=True)
    back = hosts.wait(ok, 15.0)
    assert back is not None, hosts.missing()
    print(f"presence dropped {lease_gone:.2f} s into the cut, recovered {back:.2f} s after the restore")
