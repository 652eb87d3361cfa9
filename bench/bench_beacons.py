"""Beacon latency and throughput over Zenoh on loopback (scouting off, explicit endpoints).

Figures
-------
- one-way latency p50 / p99 through :class:`comms.link.BeaconLink`
  (encode + queue + publisher thread + Zenoh + decode + validate + table),
  against bare Zenoh ``put`` / subscriber callback of the same 65-byte
  payload, measured in interleaved blocks of the same run;
- the beacon rate one process can publish and decode for 100 cars
  (100 publishers on one session, 100 validated subscriptions on another).

Latency: each method's sender is a long-lived child process (as each car's
firmware is its own process), the receiver is this one; both read
CLOCK_MONOTONIC, which all processes of a host share, so no clock sync is
involved. Messages are spaced (``GAP_S``) so the figure is latency, not
queueing. The methods take turns in blocks of ``PER_BLOCK`` messages, ``N_BLOCKS``
rounds, in an order rotated every round, so machine load hits all alike.
(Until session 12 each block was a new sender process, 6 blocks of 300: 1,800
messages a method, and the p99 of two such sets moved by +-40 % from run to
run with the machine's hiccups. Now 3,000 a method in 100-message turns, and no
process start-ups inside the measurement.) Both ends open their sessions with
:func:`comms.session.open_session`, so the bare baseline gets the same session
settings (the 16-batch REAL_TIME queue) but otherwise is a plain ``put`` and a
plain (zenoh-python default, indirect) subscriber callback.

Lost messages are counted per method: sent, but not received within 0.5 s of
the sender's exit.

Measured (issue 4), 2026-12-13 05:46-05:48 UTC, ``uptime`` load 3.8 -> 0.9 on
the 2-core development VM (other sessions' browser and recorder jobs running):
six runs of this module alternating with six of the previous revision (``git
archive HEAD``, the same bench code), medians of the six runs [us]:

======================================  ==========  =========
figure                                  before      after
======================================  ==========  =========
bare Zenoh p50 / p99                    247 / 839   235 / 839
BeaconLink p50 / p99                    331 / 1257  322 / 1071
p50 overhead over bare (runs)           34.5 %      36.3 %
                                        (24-45)     (29-46)
p99 overhead over bare (runs)           42.6 %      21.7 %
                                        (30-72)     (12-47)
p50 added by BeaconLink                 84          89
``publisher_thread=False`` p50          290         295
beacons lost (of 6 x 5,400)             12          0
======================================  ==========  =========

So: the p99 overhead target (<= 30 %) is met in the median, p99 <= 1 ms is not
(bare Zenoh's own p99 is 0.84 ms here), and the p50 overhead is unchanged at
about +85 us (35 %): the target of 30 % is missed.

Where the +85 us go (per-stage ``perf_counter`` stamps, both processes on
CLOCK_MONOTONIC, 4 x 300 beacons per method, p50): sender ``publish_beacon``
call to publisher thread awake ~40 (of which the ``Beacon`` construction ~13,
encode ~10, the eventfd write that wakes the thread ~13), the thread's ``put``
~50 against ~35 for the same put on the caller's thread, receiver
validate (decode + sequence) ~25, table + history ~6. The bare path has the
same Zenoh hops and its one ``to_bytes`` + unpack (~10). Warm, these steps cost
0.3-1.4 us each (encode 0.33, decode 1.1, validate 1.4); the first run after
an idle 0.8 ms costs 10-20x that (a lone ``struct.unpack`` 7 us, decode 20 us,
measured in one process with a sleep between calls), on this VM whose two
cores are shared. So the overhead is one thread hop (the hard requirement that
Zenoh I/O never runs on the control thread) plus a handful of cold Python
steps, each already one or two calls deep; no single step is left to remove.

Session 12 (2026-12-14 02:40-03:20 UTC, a new and faster VM: bare Zenoh p50 80-110 us where it was
230-290): the senders became long-lived (above). Five runs of this module, the old method in the
first [%]:

===========================  ====================  ==============================
figure                       6 x 300, new process  30 x 100, long-lived senders
                             per block (4 runs)    (5 runs)
===========================  ====================  ==============================
p50 overhead over bare       19.8 / 37.7 / 27.4 /  30.5 / 28.5 / 37.4 / 31.9 / 27.0
                             24.0
p99 overhead over bare       37.6 / -9.2 / 139 /   55.7 / 298 / 58.2 / 38.0 / 33.9
                             1.7
===========================  ====================  ==============================

Where the overhead goes, split with the same long-lived senders (an ad-hoc script, 2 runs of 3,000
beacons per path; a bare sender into a BeaconLink receiver and a BeaconLink sender into a bare
receiver), p50 over bare [us]: the sender's publisher thread +16 / +26 (without it, the ``Beacon``
and its encode +1 / +11), the receiver's decode, checks and table +8 / +16; both +28 / +41. So the
thread hop (the requirement that Zenoh I/O never runs on the control thread: an eventfd write, the
wake-up of a thread on the other vCPU, its GIL) is the larger share of what is left, at p50 and
more so at p99, and bare Zenoh's own path is now short enough (80-110 us) that those ~30 us are
about 30 %. Under SCHED_FIFO (both ends, as the firmware runs) every path was slower: bare p50
115-154 us, the overhead +25 / +32 us.

Session 13 (2026-12-14 04:37-04:46 UTC, the same VM, load < 0.4): the Zenoh threads that run
BeaconLink's direct callbacks keep their Python thread state (:mod:`comms.threadstate`). Before,
PyO3 made and deleted a thread state for every callback on such a thread. Measured alone (a bare
sender, receivers in one process, 4 alternating runs of 3,000 beacons a path), that cost 11-32 us
of p50 on a raw direct callback, and a BeaconLink receiver went from +14 / +20 us over bare Zenoh
(its indirect callback) to -13 / 0 us. Five interleaved pairs of this module with the previous
revision (a ``git worktree``, the same bench code) [%]:

=========================  ==============================  ==============================
figure                     before (median)                 after (median)
=========================  ==============================  ==============================
p50 overhead over bare     32.2 / 33.2 / 42.8 / 27.5 /     16.7 / 11.5 / 23.1 / 28.7 /
                           32.6 (32.6)                     21.2 (21.2)
p99 overhead over bare     37.7 / 27.6 / -25.2 / 29.2 /    -20.7 / 25.7 / 41.1 / 16.7 /
                           63.8 (29.2)                     49.4 (25.7)
runs meeting both targets  1 of 5                          3 of 5
=========================  ==============================  ==============================

Three runs before the pairs: p50 overhead 27.2 / 24.9 / 17.3 %, p99 19.8 / -13.5 / 23.8 %. The p50
target now holds in every run; the p99 overhead still moves by +-35 points from run to run (bare
Zenoh's own p99 moved 274-493 us over these runs), so about one run in four misses it.

Tried, not kept: all three senders running at once, their messages interleaved 0.8 ms apart
(so a hiccup of the machine hits every method alike, where now it hits whichever block is
running). Three runs each, with and without the senders' 0.2 ms spin before each send: everything
slower (bare p50 109-131 us), p50 overhead 27.1-30.5 %, p99 -4 to +51 %. That measures latency
under the bench's own load (three senders and the receiver on two cores, where the extra thread
of the link's path waits longest), not the latency of one beacon, so the blocks stay. Four
interleaved pairs of that variant (with the spin) against the previous revision: p50 overhead
35.6-44.1 % (median 42) before, 26.3-30.4 % (median 29.7) after; p99 overhead 27-92 % before,
-18 to +19 % after. So the change holds under that load too, with the p50 at the target.

Where the p99 overhead comes from: the publisher thread's hop, whose wake-up has a tail of its own.
One run of :func:`latency` (3,000 a method), quantiles [us]:

=========  ===  ===  ===  ===  ===  ====
path       p50  p90  p95  p98  p99  99.5
=========  ===  ===  ===  ===  ===  ====
bare        91  146  173  216  252   356
link       109  174  206  264  312   473
inline      94  154  183  222  257   333
=========  ===  ===  ===  ===  ===  ====

The link's excess grows from 18 us at p50 to 60 at p99, while ``publisher_thread=False`` stays
within 3-5 us of bare throughout. Twice the samples (60 rounds, four runs) did not steady the
figure: p99 overhead 33.9 / 26.1 / 44.6 / 15.0 %, p50 25.1 / 23.2 / 21.5 / 21.2 %. Pinning the
publisher thread to its caller's CPU, or making it follow the caller's CPU (``sched_getcpu`` at
each publish), moved the p99 excess within the same run-to-run spread (6,000 beacons a path, 5 runs:
unpinned +105 / +78 / +87 / +55 / -7 us, pinned +54 / +57 / +103 / +46 / +54, following +45 / +72
/ +11), so neither was kept. The p99 overhead is at its target, not under it.

Session 7: the receive path was the
larger share. Stamped in the receiver, BeaconLink's handler took p50 37 us
before the beacon was in the table: ``str(sample.key_expr)`` 7.4,
``to_bytes`` 3.3, the lock 3.6, validate 17.8, table and history 3.8; and
zenoh-python's default (indirect) callback adds a Python thread between
Zenoh's network thread and the handler, one more wake-up. Three changes:
the handlers run on Zenoh's thread (``direct_callbacks=True``, now the
default), the beacon handler takes its key from its subscription, and
``Beacon`` is built with one dict (its frozen dataclass ``__init__`` set 8
fields one ``object.__setattr__`` at a time). Eleven interleaved pairs with
the previous revision (a ``git worktree`` of it, the same bench code),
14:37-14:55 UTC, load 0.7-1.7 [us]:

======================================  =====================  =====================
figure                                  before: median (range)  after: median (range)
======================================  =====================  =====================
p50 added by BeaconLink                 100 (57-125)           73 (56-106)
p50 overhead over bare                  38 % (22-51)           29.6 % (23-46)
runs meeting p50 overhead <= 30 %       1 of 11                6 of 11
p99 BeaconLink                          973 (728-1454)         984 (619-1549)
p99 bare Zenoh                          672 (511-873)          809 (654-1002)
beacons lost                            0                      0
======================================  =====================  =====================

So the p50 overhead target (<= 30 %) is now met in the median and in about
half of the runs (before: 1 in 11); the run-to-run spread of bare Zenoh itself (p50 229-291 us) is as
large as what is left. The p99 did not move (it is the machine's: bare
Zenoh's own p99 spans 0.51-1.00 ms across these runs), and <= 1 ms is met
in 6 of 11 runs, before and after.

The lost beacons (5 of 5,400 in the issue's run; 0-40 per run before, bursts
of 2-15 consecutive seqs in any of the three methods, bare Zenoh included)
were Zenoh's congestion control DROP at the sender: an ``express`` message is
a batch of its own and the REAL_TIME queue held only 2 batches, so when the
sender's TX thread was descheduled the next ``put`` waited
``wait_before_drop`` (measured: puts of 1.08-1.12 ms) and the message was dropped.
Not the bench's counting (the missing seqs were never delivered, and no late
arrivals), not the link's queue (``queue_drops`` 0), not a validation
rejection (``rejected`` all 0). With 16 batches
(:data:`comms.session.REAL_TIME_QUEUE_BATCHES`), and with BLOCK, 10 x 300
messages while two busy-loop processes kept both cores loaded lost none,
against 36 with the default queue in the same interleaved run.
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
