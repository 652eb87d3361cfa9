"""comms.session + comms.link with REAL Zenoh sessions on 127.0.0.1 (no mocks).

Every session: peer mode, multicast scouting off, explicit loopback endpoints.
"""
from __future__ import annotations

import argparse
import contextlib
import json
import math
import os
import random
import subprocess
import sys
import textwrap
import time
from collections.abc import Callable, Iterator

import pytest
import zenoh

from comms import messages as m
from comms.link import BeaconLink
from comms.messages import Beacon, SafetyMode, Telemetry
from comms.session import ZenohConfig, free_port, loopback_mesh, open_session
from base.topology import hears, hears_reference
from base.errors import CommsError

pytestmark = pytest.mark.timeout(30)

FLEET = "tfleet"
T = 0.02  # beacon period [s] of the staleness test (50 Hz, as the scenarios)
T_SLOW = 0.5  # beacon period [s] elsewhere: staleness 1.5 s, so a loaded machine cannot make tests flaky


def until(pred: Callable[[], bool], timeout_s: float = 3.0, step_s: float = 0.002) -> bool:
    end = time.monotonic() + timeout_s
    while time.monotonic() < end:
        if pred():
            return True
        time.sleep(step_s)
    return pred()


class Car:
    """A link plus a sequence counter, for tests."""

    def __init__(self, link: BeaconLink) -> None:
        self.link, self.seq = link, 0

    def beacon(self, x_m: float = 0.0) -> int:
        s = self.seq
        self.link.publish_beacon(Beacon(time.time(), self.link.robot_id, s, x_m, 0.5, x_m, 0.5, SafetyMode.BALANCING))
        self.seq += 1
        return s


@pytest.fixture
def fleet() -> Iterator[Callable[..., dict[str, Car]]]:
    made: list[BeaconLink] = []

    def make(ids: list[str], edges: list[tuple[str, str]], directed: bool, reference_to: list[str] = (),
             period_s: float = T_SLOW, **kw: object) -> dict[str, Car]:
        cfgs = loopback_mesh(len(ids))
        h = hears(ids, edges, directed)
        cars = {}
        for cfg, rid in zip(cfgs, ids):
            link = BeaconLink(cfg, FLEET, rid, h[rid], hears_reference(rid, reference_to),
                              beacon_period_s=period_s, **kw)
            made.append(link)
            cars[rid] = Car(link)
        return cars

    yield make
    for link in made:
        link.close()


def connect(cars: dict[str, Car], timeout_s: float = 3.0) -> None:
    """Publish from every car until every link has a fresh beacon from all it hears."""
    end = time.monotonic() + timeout_s
    while time.monotonic() < end:
        for c in cars.values():
            c.beacon()
        time.sleep(T)
        if all(not c.link.snapshot(c.link.now()).missing for c in cars.values()):
            return
    raise AssertionError({r: c.link.snapshot(c.link.now()).missing for r, c in cars.items()})


def raw_peer_of(listen_ep: str) -> zenoh.Session:
    """A bare session (no listener) connected to one endpoint, for injecting payloads."""
    return open_session(ZenohConfig(listen=[], connect=[listen_ep]))


def loopback_endpoint(car: Car) -> str:
    """The car's listen endpoint."""
    return car.link.config.listen[0]


@contextlib.contextmanager
def injector(car: Car) -> Iterator[zenoh.Session]:
    """A raw session connected to ``car``'s link, given once its routes have settled; closed after."""
    sess = raw_peer_of(loopback_endpoint(car))
    try:
        time.sleep(0.3)
        yield sess
    finally:
        sess.close()


# ---------------------------------------------------------------------------- session

def test_session_defaults_are_network_safe() -> None:
    conf = ZenohConfig(listen=["tcp/127.0.0.1:1"], connect=[]).to_zenoh()
    assert json.loads(conf.get_json("scouting/multicast/enabled")) is False
    assert json.loads(conf.get_json("listen/endpoints")) == ["tcp/127.0.0.1:1"]
    assert json.loads(conf.get_json("connect/endpoints")) == []
    # An empty listen list means listen nowhere (Zenoh's own default is every interface).
    assert json.loads(ZenohConfig().to_zenoh().get_json("listen/endpoints")) == []
    assert json.loads(ZenohConfig(multicast_scouting=True).to_zenoh().get_json("scouting/multicast/enabled")) is True


def test_real_time_queue_is_deep_enough_for_beacon_bursts() -> None:
    # Zenoh's default of 2 batches lost bursts of express beacons (congestion control DROP) whenever
    # the sender's TX thread was descheduled for ~3 ms; see comms.session.REAL_TIME_QUEUE_BATCHES.
    from comms.session import REAL_TIME_QUEUE_BATCHES

    conf = ZenohConfig(listen=["tcp/127.0.0.1:1"]).to_zenoh()
    assert json.loads(conf.get_json("transport/link/tx/queue/size/real_time")) == REAL_TIME_QUEUE_BATCHES == 16
    assert json.loads(conf.get_json("transport/link/tx/queue/size/data")) == 2  # the other priorities: untouched
    extra = {"transport/link/tx/queue/size/real_time": 4}
    assert json.loads(ZenohConfig(extra=extra).to_zenoh().get_json("transport/link/tx/queue/size/real_time")) == 4


THREADS_CHILD = textwrap.dedent("""
    import json, os, sys, time
    from comms.session import loopback_mesh, open_session
    a, b = loopback_mesh(2)
    sa, sb = open_session(a), open_session(b)
    got = []
    sub = sb.declare_subscriber("dualbeacon/threads/x", lambda s: got.append(s.payload.to_bytes()))
    end = time.monotonic() + 10
    while not got and time.monotonic() < end:
        sa.put("dualbeacon/threads/x", b"1")
        time.sleep(0.02)
    names = sorted(open(f"/proc/self/task/{t}/comm").read().strip() for t in os.listdir("/proc/self/task"))
    print(json.dumps({"env": os.environ.get("ZENOH_RUNTIME"), "got": len(got), "threads": names}))
    sub.undeclare(); sa.close(); sb.close()
""")


@pytest.mark.parametrize("user_value", [None, "(rx: (worker_threads: 2))"])
def test_zenoh_pools_hand_their_sockets_to_rx_unless_the_user_says(repo_root: object,
                                                                   user_value: str | None) -> None:
    # Two real sessions linked on loopback in a child process (Zenoh reads ZENOH_RUNTIME once per process).
    from comms.session import ZENOH_RUNTIME_DEFAULT

    env = {k: v for k, v in os.environ.items() if k != "ZENOH_RUNTIME"}
    env["PYTHONPATH"] = str(repo_root)
    if user_value is not None:
        env["ZENOH_RUNTIME"] = user_value
    out = subprocess.run([sys.executable, "-c", THREADS_CHILD], capture_output=True, text=True, env=env,
                         timeout=60, check=True).stdout
    got = json.loads(out.strip().splitlines()[-1])
    assert got["got"] >= 1, "the two sessions never exchanged a message"
    pools = [t.rsplit("-", 1)[0] for t in got["threads"] if t.rsplit("-", 1)[-1].isdigit()]
    if user_value is None:
        assert got["env"] == ZENOH_RUNTIME_DEFAULT
        # the accepted and the dialled link are both served by rx's own reactor: no acc-*/net-* thread
        assert "acc" not in pools and "net" not in pools, got["threads"]
        assert "rx" in pools and "tx" in pools, got["threads"]
    else:
        assert got["env"] == user_value  # the user's layout wins
        assert "acc" in pools and "net" in pools and "rx" in pools, got["threads"]


def test_a_zenoh_runtime_zenoh_cannot_parse_is_a_clear_error(repo_root: object) -> None:
    # Zenoh panics on it at the first open (a Rust panic, pyo3's PanicException: a BaseException)
    env = {**os.environ, "PYTHONPATH": str(repo_root), "ZENOH_RUNTIME": "(bogus: (worker_threads: 1))"}
    code = textwrap.dedent("""
        from comms.session import loopback_mesh, open_session
        from base.errors import CommsError
        try:
            open_session(loopback_mesh(1)[0]).close()
            print("OPENED")
        except CommsError as exc:
            print("COMMS-ERROR", exc)
    """)
    out = subprocess.run([sys.executable, "-c", code], capture_output=True, text=True, env=env, timeout=60)
    assert out.returncode == 0, out.stderr[-2000:]
    line = out.stdout.strip().splitlines()[-1]
    assert line.startswith("COMMS-ERROR cannot open zenoh peer session: Zenoh panicked"), out.stdout
    assert "ZENOH_RUNTIME='(bogus: (worker_threads: 1))'" in line and "bogus" in line.split("Environment")[0]


def test_wakeup_coalesces_and_never_loses_a_wake() -> None:
    import threading

    from comms.pubthread import Wakeup

    w = Wakeup()
    w.set()
    w.set()
    w.wait()  # returns at once: set before wait
    woke: list[float] = []
    th = threading.Thread(target=lambda: (w.wait(), woke.append(time.monotonic())), daemon=True)
    th.start()
    time.sleep(0.05)
    assert not woke  # the two sets above were one wake-up
    w.set()
    th.join(2.0)
    assert woke
    w.close()
    w.close()
    assert w.closed


def test_publisher_thread_wakes_for_every_beacon(fleet: Callable[..., dict[str, Car]]) -> None:
    """Single beacons with pauses (the thread sleeps in between), bursts, and telemetry mixed in:
    none waits for a later publish to be sent (the armed wake-up protocol loses no wake-up)."""
    cars = fleet(["A", "B"], [("A", "B")], directed=True)
    connect(cars)
    a, b = cars["A"].link, cars["B"].link
    rng = random.Random(4)
    for i in range(60):
        if i % 7 == 0:
            a.publish_telemetry(Telemetry(0.0, "A", i))
        burst = rng.choice((1, 1, 1, 3))
        for _ in range(burst):
            s = cars["A"].beacon()
        assert b.wait_for({"A": s}, 2.0), (i, a.counters())  # no later publish needed to flush it
        time.sleep(rng.choice((0.0, 0.001, 0.005)))
    assert a.flush(2.0)
    c = a.counters()
    assert c["publish_errors"] == 0 and c["queue_drops"] == 0 and c["telemetry_published"] == 9


def test_beacon_that_cannot_be_encoded_is_counted_not_raised(fleet: Callable[..., dict[str, Car]]) -> None:
    cars = fleet(["A", "B"], [("A", "B")], directed=True)
    a = cars["A"].link
    a.publish_beacon(Beacon(0.0, "A", -1, 0, 0, 0, 0))  # seq out of u32 range: caught on the caller's thread
    a.publish_beacon(Beacon(0.0, "A", 0, "x", 0, 0, 0))  # type: ignore[arg-type]
    assert a.flush(1.0)
    c = a.counters()
    assert c["publish_errors"] == 2 and c["published"] == 0 and c["queue_drops"] == 0


def test_session_errors_name_the_endpoint() -> None:
    port = free_port()
    first = open_session(ZenohConfig(listen=[f"tcp/127.0.0.1:{port}"]))
    try:
        with pytest.raises(CommsError, match=f"tcp/127.0.0.1:{port}"):
            open_session(ZenohConfig(listen=[f"tcp/127.0.0.1:{port}"]))
    finally:
        first.close()
    with pytest.raises(CommsError, match="nonsense"):
        open_session(ZenohConfig(listen=["nonsense"]))
    with pytest.raises(CommsError, match="mode"):
        open_session(ZenohConfig(mode="sideways"))


def test_config_from_scenario_block() -> None:
    block = {"mode": "client", "listen": [], "connect": ["tcp/127.0.0.1:7447"], "multicast_scouting": False}
    c = ZenohConfig.from_dict(block)
    assert (c.mode, c.listen, c.connect, c.multicast_scouting) == ("client", [], ["tcp/127.0.0.1:7447"], False)
    c = ZenohConfig.from_dict(block, connect=["tcp/127.0.0.1:9"], mode=None)
    assert c.connect == ["tcp/127.0.0.1:9"] and c.mode == "client"
    assert ZenohConfig.from_dict(None) == ZenohConfig()


def test_loopback_mesh_shape() -> None:
    cfgs = loopback_mesh(3, base_port=17000)
    assert [c.listen for c in cfgs] == [["tcp/127.0.0.1:17000"], ["tcp/127.0.0.1:17001"], ["tcp/127.0.0.1:17002"]]
    assert cfgs[2].connect == ["tcp/127.0.0.1:17000", "tcp/127.0.0.1:17001"]
    assert all(not c.multicast_scouting for c in cfgs)


# ---------------------------------------------------------------------------- beacons

def test_round_trip_two_sessions(fleet: Callable[..., dict[str, Car]]) -> None:
    cars = fleet(["A", "B"], [("A", "B")], directed=False)
    connect(cars)
    a, b = cars["A"], cars["B"]
    s = a.beacon(x_m=1.25)
    assert b.link.wait_for({"A": s}, 2.0)
    now = b.link.now()
    snap = b.link.snapshot(now)
    got = snap.neighbours["A"]
    assert set(snap.ages_s) == {"A"} and snap.ages_s["A"] == pytest.approx(b.link.table.age_s("A", now))
    assert 0.0 <= snap.ages_s["A"] < 2.0
    assert (got.robot_id, got.seq, got.x_m, got.v_m_s, got.obs_x_m, got.mode) == ("A", s, 1.25, 0.5, 1.25,
                                                                                  SafetyMode.BALANCING)
    c = b.link.counters()
    assert c["accepted"] == c["received"] and c["published"] >= 1 and sum(
        v for k, v in c["rejected"].items() if k != "restart") == 0


def test_topology_driven_subscriptions(fleet: Callable[..., dict[str, Car]]) -> None:
    # Directed cycle of the paper's figure 2: A hears C, B hears A, C hears B.
    cars = fleet(["A", "B", "C"], [("C", "A"), ("A", "B"), ("B", "C")], directed=True)
    connect(cars)
    for _ in range(20):
        for c in cars.values():
            c.beacon()
        time.sleep(0.002)
    for c in cars.values():
        assert c.link.flush()
    assert cars["A"].link.wait_for({"C": cars["C"].seq - 1}, 2.0)
    time.sleep(0.05)
    for rid, heard in (("A", "C"), ("B", "A"), ("C", "B")):
        link = cars[rid].link
        snap = link.snapshot(link.now())
        assert list(snap.neighbours) == [heard]
        # Everything that arrived was from the heard car: nothing else was even delivered.
        cnt = link.counters()
        assert cnt["received"] == cnt["accepted"] <= cars[heard].seq
        assert cnt["accepted"] >= 20
        assert link.validator.counts["unexpected"] == 0


def test_reference_only_to_reference_to(fleet: Callable[..., dict[str, Car]]) -> None:
    cars = fleet(["A", "B"], [("A", "B")], directed=True, reference_to=["A"])
    connect(cars)
    sess = raw_peer_of(loopback_endpoint(cars["A"]))
    sess2 = raw_peer_of(loopback_endpoint(cars["B"]))
    try:
        time.sleep(0.2)
        for k in range(5):
            sess.put(m.reference_key(FLEET), m.encode_reference(m.Reference(time.time(), k, 0.1 * k, 0.5)))
            sess2.put(m.reference_key(FLEET), m.encode_reference(m.Reference(time.time(), 100 + k, 0.1 * k, 0.5)))
            time.sleep(0.01)
        a = cars["A"].link
        assert until(lambda: (a.snapshot(a.now()).reference or m.Reference(0, -1, 0, 0)).seq >= 104)
        time.sleep(0.1)
        b = cars["B"].link
        assert b.snapshot(b.now()).reference is None and b.reference_received() is None
        # backwards reference is rejected and counted
        sess.put(m.reference_key(FLEET), m.encode_reference(m.Reference(time.time(), 1, 0.0, 0.0)))
        assert until(lambda: a.counters()["reference_rejected"]["sequence"] >= 1)
        assert a.snapshot(a.now()).reference.seq == 104
    finally:
        sess.close()
        sess2.close()


def test_staleness_degrades_within_three_periods_and_recovers(fleet: Callable[..., dict[str, Car]]) -> None:
    cars = fleet(["A", "B", "C"], [("A", "B"), ("C", "B")], directed=True, period_s=T)
    connect(cars)
    b = cars["B"].link
    # Beacons at 50 Hz from both, then A stops while C goes on.
    t_next = time.monotonic()
    for _ in range(10):
        cars["A"].beacon()
        cars["C"].beacon()
        t_next += T
        time.sleep(max(0.0, t_next - time.monotonic()))
    assert b.wait_for({"A": cars["A"].seq - 1}, 1.0)
    now = b.now()  # the link's clock is time.monotonic
    t_last_a = now - b.table.age_s("A", now)  # when A's last beacon arrived
    degraded_at = None
    while time.monotonic() - t_last_a < 10 * T:
        cars["C"].beacon()
        t_next += T
        while time.monotonic() < t_next:
            if degraded_at is None and "A" in b.snapshot(b.now()).missing:
                degraded_at = time.monotonic()
            time.sleep(0.001)
    assert degraded_at is not None
    assert degraded_at - t_last_a <= 3 * T + 0.02, degraded_at - t_last_a
    assert degraded_at - t_last_a >= 3 * T - 0.005
    # C, still publishing, stays in (retry: on a loaded machine one of its beacons may be late).
    assert until(lambda: (cars["C"].beacon(), b.snapshot(b.now()).missing == ["A"])[1], 1.0, T)
    assert "C" in b.snapshot(b.now()).neighbours
    # A comes back.
    assert until(lambda: (cars["A"].beacon(), cars["C"].beacon(), b.snapshot(b.now()).missing == [])[2], 1.0, T)


def test_restarted_sender_rejoins(fleet: Callable[..., dict[str, Car]]) -> None:
    # bounds are generous: this checks that a restart rejoins, not how fast (a loaded 2-core machine)
    cars = fleet(["A", "B"], [("A", "B")], directed=True)
    connect(cars)
    b = cars["B"].link
    ep = loopback_endpoint(cars["B"])
    for _ in range(30):
        cars["A"].beacon()
    assert b.wait_for({"A": cars["A"].seq - 1}, 5.0)
    cars["A"].link.close()
    assert until(lambda: "A" not in b.alive_peers(), 10.0)
    # A new process for A starts again at seq 0, on a fresh port.
    a2 = BeaconLink(ZenohConfig(listen=[f"tcp/127.0.0.1:{free_port()}"], connect=[ep]), FLEET, "A", [], False,
                    beacon_period_s=T)
    try:
        car = Car(a2)
        assert until(lambda: (car.beacon(), b.snapshot(b.now()).missing == [])[1], 10.0, 0.02)
        assert b.validator.counts["sequence"] == 0
    finally:
        a2.close()


def test_every_bad_input_is_counted_and_dropped(fleet: Callable[..., dict[str, Car]]) -> None:
    cars = fleet(["A", "B"], [("A", "B")], directed=True)
    connect(cars)
    b = cars["B"].link
    base = b.counters()
    with injector(cars["B"]) as sess:
        key_a = m.beacon_key(FLEET, "A")
        good = m.encode_beacon(Beacon(0.0, "A", 10_000, 0, 0, 0, 0))
        bad = {
            "decode": good[:-3],
            "version": good[:2] + b"\x02" + good[3:],
            "non_finite": m.BEACON_STRUCT.pack(b"DB", 1, 1, 0.0, 10_001, b"A", 0.0, math.inf, 0, 0, 1),
            "sender_mismatch": m.encode_beacon(Beacon(0.0, "B", 10_002, 0, 0, 0, 0)),
        }
        for payload in bad.values():
            sess.put(key_a, payload)
        sess.put(key_a, good)
        sess.put(key_a, good)  # repeated
        sess.put(key_a, m.encode_beacon(Beacon(0.0, "A", 9_999, 0, 0, 0, 0)))  # backwards
        expect = {r: 1 for r in bad}
        expect["sequence"] = 2
        assert until(lambda: all(b.counters()["rejected"][r] - base["rejected"][r] >= n for r, n in expect.items()))
        time.sleep(0.05)
        c = b.counters()
        for r, n in expect.items():
            assert c["rejected"][r] - base["rejected"][r] == n, r
        assert c["accepted"] - base["accepted"] == 1
        assert b.snapshot(b.now()).neighbours["A"].seq == 10_000


def test_a_wildcard_put_counts_only_for_the_car_it_names(fleet: Callable[..., dict[str, Car]]) -> None:
    """Zenoh delivers a put on ``beacon/*`` to every beacon subscription. A handler takes its key from
    its subscription, so the beacon must name that subscription's car: C (hearing A and B) accepts
    A's beacon on A's subscription and counts it as a sender mismatch on B's."""
    cars = fleet(["A", "B", "C"], [("A", "C"), ("B", "C")], directed=True)
    connect(cars)
    c = cars["C"].link
    base = c.counters()
    with injector(cars["C"]) as sess:
        sess.put(f"dualbeacon/{FLEET}/beacon/*", m.encode_beacon(Beacon(0.0, "A", 20_000, 1.5, 0, 0, 0)))
        assert until(lambda: c.counters()["rejected"]["sender_mismatch"] - base["rejected"]["sender_mismatch"] >= 1
                     and c.snapshot(c.now()).neighbours["A"].seq == 20_000)
        time.sleep(0.05)
        got = c.counters()
        assert got["rejected"]["sender_mismatch"] - base["rejected"]["sender_mismatch"] == 1
        assert got["accepted"] - base["accepted"] == 1
        assert c.snapshot(c.now()).neighbours["A"].x_m == 1.5


def test_garbage_on_every_key_never_crashes(fleet: Callable[..., dict[str, Car]]) -> None:
    ids = ["A", "B", "C"]
    cars = fleet(ids, [("A", "B"), ("B", "C"), ("A", "C")], directed=False, reference_to=ids)
    connect(cars)
    rng = random.Random(7)
    keys = [m.reference_key(FLEET), f"dualbeacon/{FLEET}/unknown", f"dualbeacon/{FLEET}/beacon/Z"]
    for r in ids:
        keys += [m.beacon_key(FLEET, r), m.telemetry_key(FLEET, r), m.alive_key(FLEET, r)]
    with injector(cars["A"]) as sess:
        for _ in range(30):
            for k in keys:
                n = rng.choice([0, 1, 4, 40, 65, 66, 200, 5000])
                payload = bytes(rng.getrandbits(8) for _ in range(n))
                if rng.random() < 0.3 and n >= 4:
                    payload = b"DB\x01" + payload[3:]  # get past the magic sometimes
                sess.put(k, payload)
        sess.put(m.beacon_key(FLEET, "A"), m.encode_beacon(Beacon(0.0, "A", 2**31, 0, 0, 0, 0)))
        assert until(lambda: "A" in cars["B"].link.snapshot(cars["B"].link.now()).neighbours
                     and cars["B"].link.snapshot(cars["B"].link.now()).neighbours["A"].seq == 2**31)
        # All links alive and still exchanging beacons; garbage counted.
        for c in cars.values():
            c.seq = 2**31 + 1
        connect(cars)
        for c in cars.values():
            cnt = c.link.counters()
            assert cnt["rejected"]["decode"] + cnt["rejected"]["version"] > 0
            assert cnt["rejected"]["internal"] == 0
            assert sum(cnt["reference_rejected"].values()) > 0


# ---------------------------------------------------------------------------- presence

def test_liveliness_on_close(fleet: Callable[..., dict[str, Car]]) -> None:
    cars = fleet(["A", "B", "C"], [("A", "B")], directed=False)
    a = cars["A"].link
    assert until(lambda: a.alive_peers() == {"B", "C"})
    cars["C"].link.close()
    assert until(lambda: a.alive_peers() == {"B"})


CHILD = textwrap.dedent("""
    import sys, time
    from comms.link import BeaconLink
    from comms.messages import Beacon
    from comms.session import ZenohConfig
    link = BeaconLink(ZenohConfig(listen=[], connect=[sys.argv[1]]), sys.argv[2], "K", [], False)
    print("ready", flush=True)
    t, k = time.monotonic(), 0
    while True:  # a firmware: beacons at 50 Hz, seq from 0
        link.publish_beacon(Beacon(time.time(), "K", k, 0.01 * k, 0.5, 0.01 * k, 0.5))
        k += 1
        t += 0.02
        time.sleep(max(0.0, t - time.monotonic()))
""")


def test_killed_firmware_degrades_neighbour_and_restart_rejoins(fleet: Callable[..., dict[str, Car]],
                                                                repo_root: object) -> None:
    cars = fleet(["A", "K"], [("K", "A")], directed=True, period_s=T)
    a = cars["A"].link
    cars["K"].link.close()  # the in-process K goes; a child process plays K
    assert until(lambda: "K" not in a.alive_peers())
    env = dict(os.environ, PYTHONPATH=str(repo_root))

    def start() -> subprocess.Popen[str]:
        p = subprocess.Popen([sys.executable, "-c", CHILD, loopback_endpoint(cars["A"]), FLEET],
                             stdout=subprocess.PIPE, text=True, env=env)
        assert p.stdout is not None and p.stdout.readline().strip() == "ready"
        return p

    children = [start()]
    try:
        assert until(lambda: "K" in a.alive_peers() and a.snapshot(a.now()).missing == [], 5.0)
        children[0].kill()
        children[0].wait(5)
        t0 = time.monotonic()
        assert until(lambda: a.snapshot(a.now()).missing == ["K"], 2.0)
        degraded_s = time.monotonic() - t0
        assert degraded_s <= 3 * T + 0.05, degraded_s  # within 3 beacon periods (+ load slack)
        assert until(lambda: "K" not in a.alive_peers(), 2.0)  # the TCP link closes at once; no lease wait
        # Restart: the new process starts again at seq 0 and is accepted.
        children.append(start())
        assert until(lambda: a.snapshot(a.now()).missing == [] and "K" in a.alive_peers(), 5.0)
        assert a.validator.counts["sequence"] == 0
    finally:
        for c in children:
            if c.poll() is None:
                c.kill()
                c.wait(5)


# ---------------------------------------------------------------------------- lockstep + queues

def test_wait_for_is_bounded_and_exact(fleet: Callable[..., dict[str, Car]]) -> None:
    cars = fleet(["A", "B"], [("A", "B")], directed=True)
    connect(cars)
    b = cars["B"].link
    t0 = time.monotonic()
    assert not b.wait_for({"A": 10_000}, 0.1)
    assert 0.09 <= time.monotonic() - t0 < 0.5
    s1 = cars["A"].beacon(x_m=1.0)
    s2 = cars["A"].beacon(x_m=2.0)  # A runs one step ahead
    assert b.wait_for({"A": s1}, 2.0) and b.wait_for({"A": s2}, 2.0)
    assert b.beacons_at({"A": s1})["A"].x_m == 1.0  # the step k-1 beacon, not the newest
    assert b.wait_for({}, 0.0)
    with pytest.raises(ValueError):
        b.wait_for({"Z": 1}, 0.1)


def test_queue_drop_oldest_is_counted(fleet: Callable[..., dict[str, Car]]) -> None:
    cars = fleet(["A", "B"], [("A", "B")], directed=True, queue_len=4)
    connect(cars)
    a = cars["A"].link
    base = a.counters()
    n = 5000
    per_call_s = []
    for _ in range(n):
        t0 = time.perf_counter()
        cars["A"].beacon()
        per_call_s.append(time.perf_counter() - t0)
    assert a.flush(3.0)
    c = a.counters()
    assert (c["published"] - base["published"]) + (c["queue_drops"] - base["queue_drops"]) == n
    per_call_s.sort()
    assert per_call_s[n // 2] < 50e-6  # publish_beacon never waits for Zenoh (median; the max is load noise)
    # the newest beacon always survives drop-oldest
    assert cars["B"].link.wait_for({"A": cars["A"].seq - 1}, 2.0)


def test_telemetry_published(fleet: Callable[..., dict[str, Car]]) -> None:
    cars = fleet(["A", "B"], [("A", "B")], directed=True)
    got: list[m.Telemetry] = []
    sess = raw_peer_of(loopback_endpoint(cars["A"]))
    sub = sess.declare_subscriber(m.telemetry_key(FLEET, "A"),
                                  lambda s: got.append(m.decode_telemetry(s.payload.to_bytes(), str(s.key_expr))))
    try:
        time.sleep(0.3)
        t = Telemetry(time.time(), "A", 0, SafetyMode.DEGRADED, ("B",), {"pitch_rad": 0.01})
        assert until(lambda: (cars["A"].link.publish_telemetry(t), bool(got))[1], 3.0, 0.05)
        assert got[0].missing_ids == ("B",) and got[0].mode == SafetyMode.DEGRADED
    finally:
        sub.undeclare()
        sess.close()


# ---------------------------------------------------------------------------- remote

def test_remote_scripted_publishes_aperiodic_reference(fleet: Callable[..., dict[str, Car]],
                                                       repo_root: object) -> None:
    from tools import cmd_remote as remote

    cars = fleet(["A", "B"], [("A", "B")], directed=True, reference_to=["A"])
    a = cars["A"].link
    seen: list[tuple[int, float]] = []
    sub = a.session.declare_subscriber(m.reference_key(FLEET), lambda s: seen.append(
        (m.decode_reference(s.payload.to_bytes()).seq, time.monotonic())))
    parser = argparse.ArgumentParser()
    remote.add_arguments(parser)
    scen = os.path.join(str(repo_root), "scenarios", "paper", "first_order_directed.yaml")
    args = parser.parse_args(["--scenario", scen, "--fleet", FLEET, "--duration", "1.5",
                              "--zenoh-connect", loopback_endpoint(cars["A"]), "--start-delay", "0.3"])
    try:
        assert remote.main(args) == 0
        assert until(lambda: len(seen) >= 4)
        seqs = [s for s, _ in seen]
        assert seqs == sorted(seqs) and seqs[0] == 0
        gaps = [t1 - t0 for (_, t0), (_, t1) in zip(seen, seen[1:])]
        # the 0.2-0.5 s keep-alive bound itself is checked in the pure test; here only load-proof bounds
        assert max(gaps) < 1.5 and len({round(g, 3) for g in gaps}) > 1
        ref = a.reference_received()
        from base.config import load_scenario

        x0 = load_scenario(scen).reference.x0_m
        assert ref is not None and ref[0].v_m_s == 0.5 and 0.0 < ref[0].x_m - x0 <= 0.5 * 1.5 + 1e-9
    finally:
        sub.undeclare()


def test_remote_interactive_keys_over_a_pipe(fleet: Callable[..., dict[str, Car]], repo_root: object) -> None:
    cars = fleet(["A", "B"], [("A", "B")], directed=True, reference_to=["A"])
    a = cars["A"].link
    speeds: list[float] = []
    sub = a.session.declare_subscriber(m.reference_key(FLEET), lambda s: speeds.append(
        m.decode_reference(s.payload.to_bytes()).v_m_s))
    scen = os.path.join(str(repo_root), "scenarios", "paper", "first_order_directed.yaml")
    env = dict(os.environ, PYTHONPATH=str(repo_root))
    p = subprocess.Popen([sys.executable, "-m", "tools.cli", "remote", "--scenario", scen, "--interactive",
                          "--fleet", FLEET, "--zenoh-connect", loopback_endpoint(cars["A"])],
                         stdin=subprocess.PIPE, env=env, cwd=str(repo_root))
    try:
        assert until(lambda: len(speeds) >= 1, 5.0)  # the first update (speed 0) and keep-alives
        assert p.stdin is not None
        for keys in ("+", "+", "-", "x", " "):
            p.stdin.write(keys.encode())
            p.stdin.flush()
            time.sleep(0.1)
        p.stdin.write(b"q")
        p.stdin.flush()
        assert p.wait(5) == 0
        time.sleep(0.1)
        changes = [round(v, 6) for i, v in enumerate(speeds) if i == 0 or v != speeds[i - 1]]
        assert changes == [0.0, 0.1, 0.2, 0.1, 0.0], speeds
    finally:
        sub.undeclare()
        if p.poll() is None:
            p.kill()
            p.wait(5)


def test_close_is_idempotent_and_publish_after_close_is_harmless(fleet: Callable[..., dict[str, Car]]) -> None:
    cars = fleet(["A", "B"], [("A", "B")], directed=True)
    a = cars["A"].link
    a.close()
    a.close()
    cars["A"].beacon()  # queued, never sent, never raises
    a.publish_telemetry(Telemetry(0.0, "A", 0))
    assert a.snapshot(a.now()).missing == []  # A hears no one
    inline = BeaconLink(loopback_mesh(1)[0], FLEET, "Q", [], False, publisher_thread=False)
    inline.close()
    inline.publish_beacon(Beacon(0.0, "Q", 0, 0, 0, 0, 0))
    assert inline.counters()["publish_errors"] == 1


def test_queued_publisher_delivers_bursts_in_order_and_sends_the_queue_on_close():
    """comms.pubthread.QueuedPublisher (the plant's ground truth and lockstep clock): a burst, paced
    singles and what is still queued at close() all arrive, in order, over a real loopback session."""
    import threading

    from comms.pubthread import QueuedPublisher

    sub_cfg, pub_cfg = loopback_mesh(2)
    got: list[bytes] = []   # the numbered samples
    probed = threading.Event()
    done = threading.Event()

    def on_sample(sample) -> None:
        data = sample.payload.to_bytes()
        if data == b"probe":
            probed.set()
            return
        got.append(data)
        if len(got) == 401:
            done.set()

    sub_session = open_session(sub_cfg)
    try:
        sub = sub_session.declare_subscriber("dualbeacon/qp/**", on_sample)
        pub = QueuedPublisher(pub_cfg)
        deadline = time.monotonic() + 5
        while not probed.is_set() and time.monotonic() < deadline:  # until the mesh is up
            pub.put("dualbeacon/qp/probe", b"probe")
            time.sleep(0.05)
        assert probed.is_set(), "the two loopback sessions did not connect"
        for i in range(200):                       # a burst: one wake-up carries many
            pub.put("dualbeacon/qp/a", b"%d" % i)
        for i in range(200, 300):                  # paced: every put wakes the thread
            pub.put("dualbeacon/qp/b", b"%d" % i)
            time.sleep(0.0005)
        deadline = time.monotonic() + 3            # sent without close(): the thread woke for them
        while len(got) < 300 and time.monotonic() < deadline:
            time.sleep(0.005)
        assert len(got) == 300, f"only {len(got)} of the first 300 arrived before close()"
        for i in range(300, 401):                  # queued right before close(): still sent
            pub.put("dualbeacon/qp/a", b"%d" % i)
        pub.close()
        assert done.wait(5), f"{len(got)} of 401 arrived"
        assert [int(x) for x in got] == list(range(401))
        assert pub.drops == 0 and pub.errors == 0
        pub.put("dualbeacon/qp/a", b"late")        # after close: no error, no hang
        sub.undeclare()
    finally:
        sub_session.close()


def test_lockstep_fetches_each_beacon_seq_once_and_steps_on_exactly_those_beacons(tmp_path, monkeypatch) -> None:
    """Real BeaconLinks on loopback: car B's beacons of seqs 0..2 reach car A's link, and A's lockstep
    shell steps 12 times (beacon_div 4). Step k must use B's beacon of seq k // 4, as it is; the link is
    asked once per seq (the 3 steps after the first keep its arrays).

    A CarShell test, but it lives here: a test process that has opened Zenoh cannot fork, and
    test_launcher_fork runs after test_firmware_shell."""
    from firmware_py import core
    from firmware_py.firmware import CarShell
    from hal.bus import CanConfig, open_bus
    from hal.car_io import CarIO, SensorSet
    from hal.frames import EncoderSample, ImuSample
    from tests.sitl_helpers import write_scenario
    from base.config import load_scenario

    sc = load_scenario(write_scenario(tmp_path, "first_order_undirected", "two", topology={
        "directed": False, "edges": [["A", "B"]], "reference_to": []},
        robots=[{"id": "A", "offset": 0.0, "x0": 0.0}, {"id": "B", "offset": 1.0, "x0": 1.0}]))
    div = int(round(sc.rates.control_hz / sc.rates.beacon_hz))
    assert div == 4
    ca, cb = loopback_mesh(2)
    link_a = BeaconLink(ca, sc.fleet, "A", ["B"], False)
    link_b = BeaconLink(cb, sc.fleet, "B", ["A"], False)
    bus = open_bus(CanConfig("virtual", f"nbseq-{id(tmp_path)}"))
    obs_x = {0: 1.25, 1: 1.5, 2: 1.75}
    try:
        end = time.monotonic() + 10
        while not link_a.alive_peers() and time.monotonic() < end:
            time.sleep(0.02)
        for seq, x in obs_x.items():
            link_b.publish_beacon(Beacon(seq * div * 0.005, "B", seq, x - 0.1, 0.2, x, 0.3))
        assert link_a.wait_for({"B": 2}, 10.0), link_a.counters()
        asked: list[dict[str, int]] = []
        real_wait = link_a.wait_for
        monkeypatch.setattr(link_a, "wait_for", lambda want, t: asked.append(dict(want)) or real_wait(want, t))
        used: list[tuple[float, float, float]] = []
        real_step = core.step_packed

        def spy(cfg_, s, inp, enc, nb_x, nb_v, nb_off, nb_w, dt):
            used.append((float(nb_x[0, 0]), float(nb_v[0, 0]), float(nb_w[0, 0])))
            return real_step(cfg_, s, inp, enc, nb_x, nb_v, nb_off, nb_w, dt)

        shell = CarShell(sc, "A", CarIO(bus, 1), link_a, lockstep=True)  # warms the core up: before the spy
        monkeypatch.setattr(core, "step_packed", spy)
        sensors = SensorSet(ImuSample(1, 0.0, 0.0, 0.0, 9.81), EncoderSample(1, 0, 0), 0.0)
        for _ in range(3 * div):
            shell.cycle(sensors)
        assert used == [(obs_x[k // div], 0.3, 1.0) for k in range(3 * div)]
        assert asked == [{"B": 0}, {"B": 1}, {"B": 2}]
        assert shell.missing == []
    finally:
        link_a.close()
        link_b.close()
        bus.close()
