"""Issue 4: three cars on three "hosts", each with its own plant part, CAN inside, Zenoh across.

Host i is network namespace ``db<pid>s<i>`` (made and deleted here); hosts are joined pairwise by veth
links 10.232.<ij>.<i>/24 - 10.232.<ij>.<j>/24 (addresses only inside these namespaces). Each host runs

- a plant for its car only: a one-robot scenario with the car's id and CAN node id (``robots[].node_id``);
- that car's firmware with the full 3-car scenario (graph, offsets), CAN udp_multicast on the host's
  own loopback (multicast routed to ``lo``: nothing crosses a veth), Zenoh on the veth links;
- a recorder tapping the host's CAN and its firmware's Zenoh session (one run.mcap per host).

No remote: the reference is not sent (``reference_to: []``), the cars balance in formation. Cutting the
A-B link (``ip link set ... down``) must degrade A and B (each misses the other) and not C; bringing it
up again must recover them.
"""
from __future__ import annotations

import os
import shutil
import signal
import subprocess
import sys
import time

import pytest
import yaml

from tests.netns_mesh import ThreeHostMesh
from tests.sitl_helpers import DUALBEACON, PAPER, mcap_messages, xfail_if_the_machine_stalled

pytestmark = [pytest.mark.netns, pytest.mark.timeout(200)]

CARS = {1: "A", 2: "B", 3: "C"}
PORT, LOCAL_PORT = 7447, 7448
BUS = "udp_multicast:239.74.163.2"
# SCHED_FIFO, as `dualbeacon sitl` gives its control processes (as root): 9 processes on 2 cores under
# normal scheduling make the firmware miss 3 sensor periods (SENSOR_TIMEOUT FAULT) within seconds on this
# loaded machine; with it the test passes.
RT = ["--rt-priority", "50"] if os.geteuid() == 0 else []


class Hosts(ThreeHostMesh):
    def __init__(self, tmp) -> None:
        super().__init__("s", "w", 232, lo_multicast=True)
        self.tmp = tmp

    def run(self, i: int, name: str, argv: list[str]) -> subprocess.Popen:
        from hal.netns import ENV_MARKER

        log = (self.tmp / f"host{i}-{name}.log").open("wb")
        # hal.netns cannot tell a namespace with veth links from the host's when /proc/1/ns/net is not
        # readable (as here): its marker says "private namespace" for this one, which the test made itself
        # and whose links only reach the other two test namespaces.
        env = dict(os.environ, PYTHONUNBUFFERED="1")
        env[ENV_MARKER] = str(os.stat(f"/run/netns/{self.ns[i]}").st_ino)
        p = subprocess.Popen(["ip", "netns", "exec", self.ns[i], *argv], stdout=log, stderr=subprocess.STDOUT,
                             start_new_session=True, env=env)
        self.procs.append(p)
        return p


def _scenarios(tmp):
    base = yaml.safe_load((PAPER / "first_order_undirected.yaml").read_text())
    robots = [{"id": "A", "offset": 0.0, "x0": 0.0, "node_id": 1}, {"id": "B", "offset": 4.0, "x0": 4.0, "node_id": 2},
              {"id": "C", "offset": 2.0, "x0": 2.0, "node_id": 3}]
    full = dict(base, name="three_hosts", duration=60.0, robots=robots,
                topology={"directed": False, "edges": [["A", "B"], ["B", "C"], ["A", "C"]], "reference_to": []},
                reference={"x0": 0.0, "velocity": [[0.0, 0.0]]})
    (tmp / "full.yaml").write_text(yaml.safe_dump(full, sort_keys=False))
    for i, rid in CARS.items():
        part = dict(full, name=f"host{i}", robots=[robots[i - 1]],
                    topology={"directed": False, "edges": [], "reference_to": []})
        (tmp / f"plant{i}.yaml").write_text(yaml.safe_dump(part, sort_keys=False))
    return tmp / "full.yaml"


@pytest.fixture
def hosts(tmp_path):
    if os.geteuid() != 0 or shutil.which("ip") is None:
        pytest.skip("needs root and iproute2 to make network namespaces")
    h = Hosts(tmp_path)
    try:
        try:
            h.build()
        except subprocess.CalledProcessError as exc:
            pytest.skip(f"cannot make namespaces/veth here: {exc.stderr.strip()}")
        yield h
    finally:
        h.close()


def _telemetry(path, rid):
    return [(t * 1e-9, m) for _, t, m in mcap_messages(path, [f"/robot/{rid}/telemetry"])]


def test_three_hosts_link_cut_degrades_both_sides_and_recovers(hosts, tmp_path):
    """Real time on a shared machine: the checks on the recordings xfail naming a stall when one upset a
    car (:func:`xfail_if_the_machine_stalled`), and fail otherwise."""
    full = _scenarios(tmp_path)
    py = [sys.executable, "-m", "tools.cli"]
    fw = {}
    for i, rid in CARS.items():
        others = [j for j in (1, 2, 3) if j != i]
        zen = ["--zenoh-listen", f"tcp/127.0.0.1:{PORT}"]
        for j in others:
            zen += ["--zenoh-listen", f"tcp/{hosts.addr(i, j, i)}:{PORT}"]
        for j in others:
            if j < i:
                zen += ["--zenoh-connect", f"tcp/{hosts.addr(i, j, j)}:{PORT}"]
        hosts.run(i, "recorder", [*py, "record", "--scenario", str(full), "--out", str(tmp_path / f"host{i}.mcap"),
                                  "--bus", BUS, "--zenoh-connect", f"tcp/127.0.0.1:{PORT}"])
        fw[rid] = hosts.run(i, "firmware", [*py, "firmware", "--scenario", str(full), "--robot", rid, "--arm",
                                            "--bus", BUS, "--ready-timeout", "90", *RT, *zen])
        hosts.run(i, "plant", [*py, "plant", "--scenario", str(tmp_path / f"plant{i}.yaml"), "--bus", BUS,
                               "--no-zenoh", "--ready-timeout", "90", *RT])
    # wait until every firmware runs (it prints its banner, then waits for its listeners and its plant)
    end = time.monotonic() + 100
    started = False
    while time.monotonic() < end and not started:
        for p in hosts.procs:
            assert p.poll() is None, f"a host process exited early: {p.args[4:8]} -> {p.returncode}"
        started = all(b"node" in (tmp_path / f"host{i}-firmware.log").read_bytes() for i in CARS)
        time.sleep(0.2)
    assert started, "firmware did not start"
    time.sleep(12.0)        # listeners found, plants started, balancing
    t_cut = time.time()
    hosts.link(1, 2, up=False)
    hosts.link(2, 1, up=False)
    time.sleep(3.0)
    t_restore = time.time()
    hosts.link(1, 2, up=True)
    hosts.link(2, 1, up=True)
    time.sleep(4.0)
    t_end = time.time()
    for p in hosts.procs:
        assert p.poll() is None, f"a host process died: {p.args[4:8]} -> {p.returncode}"
    for p in hosts.procs:
        p.send_signal(signal.SIGINT)
    for p in hosts.procs:
        p.wait(20)
    tel = {rid: _telemetry(tmp_path / f"host{i}.mcap", rid) for i, rid in CARS.items()}
    with xfail_if_the_machine_stalled(*(tmp_path / f"host{i}.mcap" for i in CARS)):
        _check_cut_and_restore(tel, t_cut, t_restore, t_end)


def _check_cut_and_restore(tel, t_cut: float, t_restore: float, t_end: float) -> None:
    for rid, series in tel.items():
        assert series, f"no telemetry of {rid} recorded on its host"
        off = [(round(t - t_cut, 3), m["mode"], m.get("fault_cause")) for t, m in series
               if t_cut - 2.0 <= t <= t_end and int(m["mode_code"]) != 1]
        assert not off, f"{rid} not balancing (s after the cut, mode, fault cause): {off[:3]}"
    def missing(rid, t0, t1):
        return [tuple(m["missing_neighbours"]) for t, m in tel[rid] if t0 <= t <= t1]
    for rid in "ABC":
        pre = missing(rid, t_cut - 2.0, t_cut)
        assert pre and all(x == () for x in pre), (rid, set(pre))
    # cut: A misses B, B misses A (after the staleness time), C misses no one
    assert set(missing("A", t_cut + 0.5, t_restore)) == {("B",)}
    assert set(missing("B", t_cut + 0.5, t_restore)) == {("A",)}
    assert set(missing("C", t_cut, t_restore)) == {()}
    for rid, other in (("A", "B"), ("B", "A")):
        t_deg = min(t for t, m in tel[rid] if t > t_cut and other in m["missing_neighbours"])
        t_rec = min(t for t, m in tel[rid] if t > t_restore and not m["missing_neighbours"])
        print(f"three hosts: {rid} degraded {1e3 * (t_deg - t_cut):.0f} ms after the cut, fresh again "
              f"{1e3 * (t_rec - t_restore):.0f} ms after the restore")
    # restored: everyone fresh again
    for rid in "ABC":
        post = missing(rid, t_restore + 2.0, t_end)
        assert post and all(x == () for x in post), (rid, set(post))
