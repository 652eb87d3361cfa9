"""The real-time link impairs real Zenoh traffic at the receiver as configured (issue 24): the share it
drops over 10^4 beacons and the delay it adds, measured on the beacons as they reach the link's table."""
from __future__ import annotations

import time

import numpy as np
import pytest

from base.config import parse_scenario
from comms.impair import receiver_hook
from comms.link import BeaconLink
from comms.messages import Beacon, SafetyMode
from comms.session import loopback_mesh

pytestmark = pytest.mark.timeout(90)


def _scenario(network: dict) -> object:
    return parse_scenario({"name": "rt_net", "duration": 20.0, "robots": [{"id": "A"}, {"id": "B"}],
                           "topology": {"directed": True, "edges": [["A", "B"]], "reference_to": []},
                           "network": network}, "mem")


def _pair(network: dict, period_s: float) -> tuple[BeaconLink, BeaconLink]:
    sc = _scenario(network)
    ca, cb = loopback_mesh(2)
    a = BeaconLink(ca, "nfleet", "A", [], False, beacon_period_s=period_s)
    b = BeaconLink(cb, "nfleet", "B", ["A"], False, beacon_period_s=period_s, impair=receiver_hook(sc, "B"))
    return a, b


def _connect(a: BeaconLink, b: BeaconLink) -> None:
    end = time.monotonic() + 5.0
    while time.monotonic() < end and "A" not in b.alive_peers():
        time.sleep(0.01)
    time.sleep(0.3)


def test_realtime_link_drops_the_configured_share_of_1e4_beacons():
    a, b = _pair({"beacon_loss": 0.1}, 0.02)
    try:
        _connect(a, b)
        n = 10_000
        for s in range(n):
            a.publish_beacon(Beacon(time.monotonic(), "A", s, 0.0, 0.0, 0.0, 0.0, SafetyMode.BALANCING))
            if s % 10 == 9:
                time.sleep(0.003)     # ~3 k beacons/s: within the publisher's and Zenoh's queues
        end = time.monotonic() + 10.0
        while time.monotonic() < end and b.counters()["accepted"] < n - a.queue_drops:
            time.sleep(0.05)
        c = b.counters()
        got = c["accepted"]
        assert got >= 0.95 * n, (got, a.queue_drops)    # what the loopback transport delivered
        share = c["impaired_lost"] / got
        assert abs(share - 0.1) <= 0.02, share
    finally:
        a.close()
        b.close()


def test_realtime_link_delays_beacons_by_the_configured_distribution():
    lat, jit, period = 0.02, 0.01, 0.04
    a, b = _pair({"latency_s": lat, "jitter_s": jit}, period)
    try:
        _connect(a, b)
        first: dict[int, float] = {}
        n, s, t_next = 150, 0, time.monotonic()
        end = t_next + n * period + 1.0
        while time.monotonic() < end:
            now = time.monotonic()
            if s < n and now >= t_next:
                a.publish_beacon(Beacon(now, "A", s, 0.0, 0.0, 0.0, 0.0, SafetyMode.BALANCING))
                s, t_next = s + 1, t_next + period
            snap = b.snapshot(b.now())
            got = snap.neighbours.get("A")
            if got is not None and got.seq not in first:
                first[got.seq] = b.now() - got.timestamp_s
            time.sleep(0.0005)
        d = np.array(list(first.values()))
        assert len(d) >= 0.95 * n, len(d)
        # uniform on [lat, lat + jit) plus loopback transport and this loop's polling (~1 ms)
        assert np.quantile(d, 0.05) >= lat - 1e-4, np.quantile(d, 0.05)
        assert abs(np.median(d) - (lat + jit / 2)) <= 0.003, np.median(d)
        assert np.quantile(d, 0.9) <= lat + jit + 0.005, np.quantile(d, 0.9)
        assert np.quantile(d, 0.9) - np.quantile(d, 0.1) >= 0.6 * jit   # the jitter is there
        assert b.counters()["impaired_late"] >= n - 2
    finally:
        a.close()
        b.close()


@pytest.mark.netns
@pytest.mark.slow
@pytest.mark.timeout(300)
def test_realtime_sitl_impairs_each_firmwares_beacons(tmp_path):
    """A real-time ``dualbeacon sitl`` of the lossy scenario: each firmware's link lost about the configured
    share of what it accepted (the A-C link 20 %, the others 5 %, A-B also down 2 s of 20; undirected:
    each entry both ways)."""
    import re

    from tests.conftest import NETNS_ERROR, PRIVATE_NETNS
    from tests.sitl_helpers import PAPER, bus_channel, cli

    if not PRIVATE_NETNS:
        pytest.skip(f"needs a private network namespace: {NETNS_ERROR}")
    out = tmp_path / "rt"
    r = cli("sitl", PAPER.parent / "net" / "first_order_lossy.yaml", "--out", out, "--duration", "20",
            "--bus", bus_channel(), "--no-figures", timeout=240)
    assert r.returncode in (0, 1), r.stderr[-3000:]
    # expected loss share of what each car receives: its two links' mean
    ab = 0.05 + 0.95 * 0.1
    want = {"A": (ab + 0.2) / 2, "B": (ab + 0.05) / 2, "C": (0.2 + 0.05) / 2}
    for rid, share in want.items():
        text = (out / "logs" / f"firmware-{rid}.log").read_text()
        m = re.search(r"network: (\d+) of (\d+) accepted beacons lost, (\d+) late", text)
        assert m, text[-2000:]
        lost, acc, late = (int(x) for x in m.groups())
        assert acc > 1500 and abs(lost / acc - share) <= 0.03, (rid, lost, acc, share)
        assert late >= 0.9 * (acc - lost), (rid, late, acc, lost)     # 20-30 ms: every kept beacon is late
        # and per link: A-C 20 %, A-B 5 % and its outage, B-C 5 % (about 1000 beacons a link in 3-beacon bursts:
        # +-4 points is about 2 sigma)
        link_share = {("A", "C"): 0.2, ("C", "A"): 0.2, ("A", "B"): ab, ("B", "A"): ab, ("B", "C"): 0.05,
                      ("C", "B"): 0.05}
        seen = [ln for ln in text.splitlines() if "lost by sender" in ln]
        assert seen, text[-2000:]
        by = dict(re.findall(r"'(\w)': '(\d+/\d+)'", seen[-1]))
        assert len(by) == 2, seen[-1]
        for sender, frac in by.items():
            n_lost, n_seen = (int(x) for x in frac.split("/"))
            assert n_seen > 800 and abs(n_lost / n_seen - link_share[(sender, rid)]) <= 0.04, (sender, rid, frac)
