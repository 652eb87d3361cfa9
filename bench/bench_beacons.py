"""Beacon latency and throughput over Zenoh on loopback (scouting off, explicit endpoints).

Figures
-------
- one-way latency p50 / p99 through :class:`comms.link.BeaconLink` (encode, queue, publisher
  thread, Zenoh, decode, validate, table), beside bare Zenoh ``put`` / subscriber callback of the
  same 65-byte payload, and beside BeaconLink with ``publisher_thread=False``; targets: overhead
  over bare <= 30 % at p50 and at p99, p99 <= 1 ms;
- beacons lost in that run: sent, but not received by its end;
- the rate one process can publish and decode for 100 cars (100 publishers on one session, 100
  validated subscriptions on another); target: 100 cars x 50 Hz, all delivered.

Latency: each method's sender is a long-lived child process, as each car's firmware is its own
process, so no process start-up falls inside the measurement; the receiver is this process. Both
read CLOCK_MONOTONIC, which all processes of a host share, so no clock sync is needed. Messages
are spaced ``GAP_S`` apart so the figure is latency, not queueing. The methods take turns in
blocks of ``PER_BLOCK`` messages, ``N_BLOCKS`` rounds, in an order rotated every round, so the
machine's load hits all alike; one sender at a time, so the figure is one beacon's latency, not
latency under the bench's own load. Both ends open their sessions with
:func:`comms.session.open_session`, so the bare baseline has the same session settings but a plain
``put`` and zenoh-python's default (indirect) subscriber callback.
"""
from __future__ import annotations

import os
import pathlib
import struct
import subprocess
import sys
import threading
import time
from collections.abc import Callable

import numpy as np
import zenoh

from comms import messages as m
from comms.link import BeaconLink
from comms.messages import Beacon, SafetyMode
from comms.neighbours import BeaconValidator
from comms.session import ZenohConfig, free_port, loopback_mesh, open_session
from tools.bench import Figure

FLEET = "bench"
BARE_KEY = "dualbeacon/benchbare/beacon/A"
N_BLOCKS = 30         # interleaved rounds: one block of each method per round
PER_BLOCK = 100       # messages per block
GAP_S = 0.0008        # spacing between messages [s]
N_CARS = 100
ROUNDS = 60           # beacons per car in the throughput run
TIME_LIMIT_S = 30.0


def _wait_connected(check: Callable[[], bool], poke: Callable[[], object], timeout_s: float = 5.0) -> None:
    end = time.monotonic() + timeout_s
    while time.monotonic() < end and not check():
        poke()
        time.sleep(0.01)
    if not check():
        raise RuntimeError("bench sessions did not connect on loopback")


SENDER = r"""
import sys, time, zenoh
sys.path.insert(0, sys.argv[3])
from comms import messages as m
from comms.messages import Beacon
from comms.link import BeaconLink
from comms.session import ZenohConfig, open_session
mode, ep, gap, rid = sys.argv[1], sys.argv[2], float(sys.argv[4]), sys.argv[5]
cfg = ZenohConfig(listen=[], connect=[ep])

def matched(pub):
    st = pub.matching_status
    return bool(getattr(st, "matching", st))

def pace(t):
    while True:
        d = t - time.perf_counter()
        if d <= 0:
            return
        time.sleep(d - 0.0002 if d > 0.0003 else 0)

if mode == "bare":
    s = open_session(cfg)
    pub = s.declare_publisher("dualbeacon/benchbare/beacon/A", congestion_control=zenoh.CongestionControl.DROP,
                              express=True, priority=zenoh.Priority.REAL_TIME)
    send = lambda k: pub.put(m.BEACON_STRUCT.pack(m.MAGIC, 1, 1, time.perf_counter(), k, b"A", 0., 0., 0., 0., 1))
else:
    link = BeaconLink(cfg, "bench", rid, [], False, publisher_thread=(mode == "link"))
    pub = link._pub
    send = lambda k: link.publish_beacon(Beacon(time.perf_counter(), rid, k, 0., 0., 0., 0.))
end = time.monotonic() + 5
while not matched(pub) and time.monotonic() < end:
    time.sleep(0.005)
time.sleep(0.05)
print("ready", flush=True)
k = 0
for line in sys.stdin:           # "N": send N messages (seq continues), then say "sent"
    n = int(line)
    t = time.perf_counter()
    for _ in range(n):
        t += gap
        pace(t)
        send(k)
        k += 1
    print("sent", flush=True)
if mode != "bare":
    link.flush(); link.close()
"""

MODES = ("bare", "link", "inline")
#: robot id each BeaconLink sender publishes as (the receiver hears both, so their seqs never mix)
LINK_ROBOT = {"link": "A", "inline": "I"}


class _Sender:
    """One long-lived sender process of one mode: sends a block of messages when asked."""

    def __init__(self, mode: str, ep: str) -> None:
        root = str(pathlib.Path(__file__).resolve().parent.parent)
        self.proc = subprocess.Popen([sys.executable, "-c", SENDER, mode, ep, root, str(GAP_S),
                                      LINK_ROBOT.get(mode, "A")],
                                     stdin=subprocess.PIPE, stdout=subprocess.PIPE, text=True)
        self.sent = 0

    def expect(self, word: str) -> None:
        line = self.proc.stdout.readline().strip()  # type: ignore[union-attr]
        if line != word:
            raise RuntimeError(f"bench sender said {line!r}, expected {word!r} (exit {self.proc.poll()})")

    def block(self, n: int) -> None:
        self.proc.stdin.write(f"{n}\n")  # type: ignore[union-attr]
        self.proc.stdin.flush()  # type: ignore[union-attr]
        self.expect("sent")
        self.sent += n

    def close(self) -> None:
        if self.proc.stdin:
            self.proc.stdin.close()
        try:
            self.proc.wait(10)
        except subprocess.TimeoutExpired:
            self.proc.kill()


def latency() -> tuple[np.ndarray, np.ndarray, np.ndarray, dict[str, int]]:
    """Interleaved blocks, each sender a long-lived child process (as a car's firmware is), receiver here.

    ``N_BLOCKS`` rounds of ``PER_BLOCK`` messages per method; each round runs the methods in a
    rotated order, so no method always follows the same one. Both ends read CLOCK_MONOTONIC
    (``time.perf_counter`` on Linux), which is shared by all processes of one host, so one-way
    latency needs no sync.

    Returns
    -------
    (bare_s, link_s, inline_s, lost)
        Latencies [s] of bare Zenoh, BeaconLink (publisher thread) and
        BeaconLink with ``publisher_thread=False``; messages lost per method
        (``bare``, ``link``, ``inline``: sent, but not received by the end of the run).
    """
    # Two separate, unconnected receivers with distinct keys: a message must reach
    # exactly one subscriber, or the two would compete for the same delivery.
    cfg_bare, cfg_link = (ZenohConfig(listen=[f"tcp/127.0.0.1:{free_port()}"]) for _ in range(2))
    s_sub = open_session(cfg_bare)
    rx: dict[str, list[tuple[int, float]]] = {mode: [] for mode in MODES}
    by_robot = {r: rx[mode] for mode, r in LINK_ROBOT.items()}

    def on_bare(sample: zenoh.Sample) -> None:
        now = time.perf_counter()
        raw = sample.payload.to_bytes()
        ts, seq = struct.unpack_from("<dI", raw, 4)
        rx["bare"].append((seq, now - ts))

    sub = s_sub.declare_subscriber(BARE_KEY, on_bare)
    b = BeaconLink(cfg_link, FLEET, "B", list(LINK_ROBOT.values()), False,
                   on_beacon=lambda bc, _rx: by_robot[bc.robot_id].append((bc.seq, time.perf_counter() - bc.timestamp_s)))
    senders: dict[str, _Sender] = {}
    try:
        for mode in MODES:
            senders[mode] = _Sender(mode, (cfg_bare if mode == "bare" else cfg_link).listen[0])
        for s in senders.values():
            s.expect("ready")
        t_end = time.monotonic() + TIME_LIMIT_S / 2
        for r in range(N_BLOCKS):
            if time.monotonic() > t_end:
                break
            k = r % len(MODES)
            for mode in MODES[k:] + MODES[:k]:
                s = senders[mode]
                s.block(PER_BLOCK)
                end = time.monotonic() + 0.2  # the block's last messages are in flight for < 1 ms
                while len(rx[mode]) < s.sent and time.monotonic() < end:
                    time.sleep(0.001)
        time.sleep(0.2)
        lat = {mode: np.array([d for _, d in rx[mode]]) for mode in MODES}
        lost = {mode: s.sent - len({k for k, _ in rx[mode]}) for mode, s in senders.items()}
        return lat["bare"], lat["link"], lat["inline"], lost
    finally:
        for s in senders.values():
            s.close()
        sub.undeclare()
        s_sub.close()
        b.close()


def throughput_100_cars() -> tuple[float, float]:
    """Publish ROUNDS beacons for each of N_CARS cars and decode+validate them all.

    Returns
    -------
    (msgs_per_s, delivered_fraction)
    """
    cfgs = loopback_mesh(2)
    s_pub, s_sub = open_session(cfgs[0]), open_session(cfgs[1])
    ids = [f"car{i:03d}" for i in range(N_CARS)]
    validator = BeaconValidator(ids)
    lock = threading.Lock()
    done = threading.Event()
    total = N_CARS * ROUNDS
    state = {"accepted": 0, "t_last": 0.0}

    def on_sample(sample: zenoh.Sample) -> None:
        with lock:
            b = validator.accept(str(sample.key_expr), sample.payload.to_bytes(), 0.0)
            if b is not None and b.seq >= 1:
                state["accepted"] += 1
                state["t_last"] = time.perf_counter()
                if state["accepted"] >= total:
                    done.set()

    subs = [s_sub.declare_subscriber(m.beacon_key(FLEET, r), on_sample) for r in ids]
    pubs = [s_pub.declare_publisher(m.beacon_key(FLEET, r), congestion_control=zenoh.CongestionControl.BLOCK)
            for r in ids]
    try:
        # warm-up / connect: seq 0 of each car
        _wait_connected(lambda: validator.accepted >= N_CARS,
                        lambda: [p.put(m.encode_beacon(Beacon(0.0, r, 0, 0, 0, 0, 0))) for p, r in zip(pubs, ids)
                                 if r not in validator._last])
        t0 = time.perf_counter()
        for k in range(1, ROUNDS + 1):
            for p, r in zip(pubs, ids):
                p.put(m.encode_beacon(Beacon(time.time(), r, k, 0.1 * k, 0.5, 0.1 * k, 0.5, SafetyMode.BALANCING)))
        done.wait(10.0)
        with lock:
            n, t_last = state["accepted"], state["t_last"]
        return n / max(t_last - t0, 1e-9), n / total
    finally:
        for e in [*subs, *pubs]:
            e.undeclare()
        s_pub.close()
        s_sub.close()


def run() -> list[Figure]:
    """The bench's figures (see module docstring)."""
    load_before = os.getloadavg()[0]
    bare, link, inline, lost = latency()
    us = 1e6
    bp50, bp99 = np.percentile(bare, [50, 99]) * us
    lp50, lp99 = np.percentile(link, [50, 99]) * us
    ip50, ip99 = np.percentile(inline, [50, 99]) * us
    rate, frac = throughput_100_cars()
    return [
        Figure("beacon one-way latency p50 (BeaconLink, loopback)", lp50, "us", "bare zenoh put/sub, 65 B", bp50),
        Figure("beacon one-way latency p99 (BeaconLink, loopback)", lp99, "us", "bare zenoh put/sub, 65 B", bp99,
               "<= 1000 us", bool(lp99 <= 1000.0)),
        Figure("beacon latency p99 overhead over bare zenoh", 100.0 * (lp99 / bp99 - 1.0), "%", "", None,
               "<= 30 %", bool(lp99 <= 1.3 * bp99)),
        Figure("beacon latency p50 overhead over bare zenoh", 100.0 * (lp50 / bp50 - 1.0), "%", "", None,
               "<= 30 %", bool(lp50 <= 1.3 * bp50)),
        Figure("beacon latency p50 added by BeaconLink", lp50 - bp50, "us"),
        Figure("beacon latency p50, BeaconLink publisher_thread=False", ip50, "us", "bare zenoh put/sub, 65 B", bp50),
        Figure("beacon latency p99, BeaconLink publisher_thread=False", ip99, "us", "bare zenoh put/sub, 65 B", bp99,
               "<= 1000 us", bool(ip99 <= 1000.0)),
        Figure(f"beacons lost in latency run (of {len(bare) + len(link) + len(inline) + sum(lost.values())}; "
               f"bare {lost['bare']}, link {lost['link']}, inline {lost['inline']})",
               float(sum(lost.values())), "msgs"),
        Figure(f"publish+decode+validate rate, {N_CARS} cars, one process", rate, "msg/s", "", None,
               f">= {N_CARS * 50} (100 cars x 50 Hz)", bool(rate >= N_CARS * 50 and frac == 1.0)),
        Figure(f"delivered fraction, {N_CARS} cars", frac, "", "", None, "1.0", bool(frac == 1.0)),
        Figure(f"machine load average (1 min) before / after, {os.cpu_count()} cores", load_before, "",
               "after", os.getloadavg()[0]),
    ]


if __name__ == "__main__":
    from tools.bench import print_table

    print_table(run())
