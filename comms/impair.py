"""The seeded impairment model: which beacons a link loses, how late the others arrive, and when a car
hears the remote. Pure: no clock, no I/O; the same (seed, sender, receiver, seq) always gives the same
answer, so ``sim``, the lockstep firmware and the real-time link all decide alike, each on its own
(the receiving side decides; no message says what was lost).

Time is counted in control steps. Beacon seq ``s`` is sent after step ``s * beacon_div - 1`` (seq 0,
the start state, before step 0): unimpaired, step ``s * beacon_div`` is the first that uses it. A delay
of ``d`` seconds makes that ``s * beacon_div + ceil(d * control_hz)``. Step ``k`` uses the newest seq
usable by then; it is *stale* (the neighbour leaves the consensus, as
:class:`comms.neighbours.NeighbourTable` judges it) when it arrived more than :data:`STALE_PERIODS`
beacon periods before step ``k``.
"""
from __future__ import annotations

import math
import zlib
from dataclasses import dataclass
from functools import lru_cache
from typing import Callable

import numpy as np

from base.config import Scenario
from base.network import LinkImpairment, Network, Remote
from comms.messages import Beacon

#: A beacon received longer ago than this many beacon periods is stale (NeighbourTable's default).
STALE_PERIODS = 3
#: Seqs drawn past the scenario's duration (a real-time run may run a little longer).
MARGIN_SEQS = 256


def rng_for(seed: int, *names: str) -> np.random.Generator:
    """An independent random stream for ``seed`` and a tuple of names (a link, the remote)."""
    key = [int(seed)] + [zlib.crc32(n.encode()) for n in names]
    return np.random.Generator(np.random.PCG64(np.random.SeedSequence(key)))


def lost_beacons(imp: LinkImpairment, u: np.ndarray, beacon_hz: float) -> np.ndarray:
    """Which beacons are lost, from one uniform draw each.

    Parameters
    ----------
    imp : LinkImpairment
    u : ndarray of float, shape (S,)
        Uniforms in [0, 1), one per beacon.
    beacon_hz : float
        Beacon rate [Hz] (turns the mean burst from seconds into beacons).

    Returns
    -------
    ndarray of bool, shape (S,)
        i.i.d. with probability ``beacon_loss``; with ``loss_burst_s`` > 0, a Gilbert-Elliott chain
        (the bad state loses every beacon) of mean burst ``max(1, loss_burst_s * beacon_hz)`` beacons
        and the same long-run loss, started in its stationary distribution.
    """
    p = imp.beacon_loss
    if p <= 0.0:
        return np.zeros(len(u), dtype=bool)
    if imp.loss_burst_s <= 0.0:
        return u < p
    r = 1.0 / max(1.0, imp.loss_burst_s * beacon_hz)     # bad -> good
    q = min(1.0, p * r / (1.0 - p))                      # good -> bad: stationary P(bad) = p
    lost = np.empty(len(u), dtype=bool)
    bad = False
    for s, x in enumerate(u.tolist()):
        bad = (x < p) if s == 0 else ((x >= r) if bad else (x < q))
        lost[s] = bad
    return lost


@dataclass(frozen=True)
class LinkModel:
    """One directed link's beacons over a run.

    Attributes
    ----------
    arrival : ndarray of int64, shape (S,)
        The first control step that may use seq s; -1: lost.
    delay_s : ndarray of float, shape (S,)
        Its transport delay, s (NaN: lost): what the real-time link holds a beacon back by.
    newest : ndarray of int64, shape (K + 1,)
        The newest seq usable at step k; -1: none yet.
    beacon_div : int
    """

    arrival: np.ndarray
    delay_s: np.ndarray
    newest: np.ndarray
    beacon_div: int

    def at(self, k: int) -> tuple[int, bool]:
        """(the seq step ``k`` uses, -1 for none; whether it is fresh)."""
        kk = min(k, len(self.newest) - 1)
        s = int(self.newest[kk])
        if s < 0:
            return -1, False
        return s, k - int(self.arrival[s]) <= STALE_PERIODS * self.beacon_div

    def lost(self, seq: int) -> bool:
        """Whether seq is lost (a seq past the drawn ones is delivered)."""
        return 0 <= seq < len(self.arrival) and self.arrival[seq] < 0

    def delay_of(self, seq: int) -> float:
        """The delay of a delivered seq, s (past the drawn ones: none)."""
        return float(self.delay_s[seq]) if 0 <= seq < len(self.delay_s) and self.arrival[seq] >= 0 else 0.0


def link_model(net: Network, seed: int, sender: str, receiver: str, steps: int, control_hz: float,
               beacon_div: int) -> LinkModel:
    """The beacons of the link ``sender`` -> ``receiver`` over ``steps`` control steps.

    Parameters
    ----------
    net : Network
    seed : int
        The scenario's seed.
    sender, receiver : str
        Robot ids.
    steps : int
        Control steps of the run.
    control_hz : float
        Control rate [Hz].
    beacon_div : int
        Control steps per beacon.

    Returns
    -------
    LinkModel
    """
    imp = net.link(sender, receiver)
    n = steps // beacon_div + 1 + MARGIN_SEQS
    # one stream each for loss and delay: a longer draw keeps the shorter one as its prefix
    u_loss = rng_for(seed, "loss", sender, receiver).random(n)
    u_delay = rng_for(seed, "delay", sender, receiver).random(n)
    lost = lost_beacons(imp, u_loss, control_hz / beacon_div)
    send_t = np.arange(n) * beacon_div / control_hz
    for t0, t1 in net.outages_of(sender, receiver):
        lost |= (send_t >= t0) & (send_t < t1)
    delay = imp.latency_s + imp.jitter_s * u_delay
    periods = np.maximum(np.ceil(delay * control_hz - 1e-9), 0).astype(np.int64)
    arrival = np.where(lost, -1, np.arange(n, dtype=np.int64) * beacon_div + periods)
    at_step = np.full(steps + 1, -1, dtype=np.int64)
    ok = (arrival >= 0) & (arrival <= steps)
    np.maximum.at(at_step, arrival[ok], np.nonzero(ok)[0])
    return LinkModel(arrival, np.where(lost, np.nan, delay), np.maximum.accumulate(at_step), beacon_div)


def remote_targets(remote: Remote, seed: int, cars: tuple[str, ...], duration_s: float) -> list[tuple[float, str]]:
    """The remote's dwell schedule ``[(t_start_s, car), ...]`` (``one_at_a_time``): a seeded random dwell in
    ``dwell_s`` on each car, the next one drawn from the others."""
    rng = rng_for(seed, "remote")
    cur = int(rng.integers(len(cars)))
    t, out = 0.0, []
    while t <= duration_s + 1.0:
        out.append((t, cars[cur]))
        t += float(rng.uniform(remote.dwell_s[0], remote.dwell_s[1]))
        if len(cars) > 1:
            nxt = int(rng.integers(len(cars) - 1))
            cur = nxt if nxt < cur else nxt + 1
    return out


def reference_gate(sc: Scenario, robot_id: str, steps: int) -> np.ndarray:
    """Whether ``robot_id`` hears the remote at each control step, shape (steps + 1,) of bool.

    It does when it is in ``topology.reference_to``, the remote is on it (``remote.mode``) and the
    reference of this beacon period is not lost (``network.reference_loss``, i.i.d. per period).
    """
    if robot_id not in sc.topology.reference_to:
        return np.zeros(steps + 1, dtype=bool)
    hz = sc.rates.control_hz
    div = int(round(hz / sc.rates.beacon_hz))
    k = np.arange(steps + 1)
    gate = np.ones(steps + 1, dtype=bool)
    if sc.remote.mode == "one_at_a_time":
        sched = remote_targets(sc.remote, sc.seed, sc.topology.reference_to, sc.duration_s)
        starts = np.array([t for t, _ in sched])
        who = np.array([c for _, c in sched])
        gate &= who[np.searchsorted(starts, k / hz, side="right") - 1] == robot_id
    p = sc.network.reference_loss
    if p > 0:
        u = rng_for(sc.seed, "reference", robot_id).random(steps // div + 1)
        gate &= ~(u < p)[k // div]
    return gate


def run_steps(sc: Scenario) -> int:
    """Control steps of a run of ``sc``."""
    return int(round(sc.duration_s * sc.rates.control_hz))


class Impairment:
    """The model of one scenario: link models on demand, and each car's reference gate.

    Parameters
    ----------
    sc : Scenario
    steps : int, optional
        Control steps to draw for (default: the scenario's duration).
    """

    def __init__(self, sc: Scenario, steps: int | None = None) -> None:
        self.sc = sc
        self.steps = run_steps(sc) if steps is None else steps
        self.beacon_div = int(round(sc.rates.control_hz / sc.rates.beacon_hz))
        self.links = lru_cache(maxsize=None)(self._link)
        self.gates = lru_cache(maxsize=None)(self._gate)

    @property
    def beacons_ideal(self) -> bool:
        """No beacon is lost or late: step k uses seq k // beacon_div of every neighbour."""
        n = self.sc.network
        return n.default.ideal and all(i.ideal for _, i in n.links) and not n.outages

    @property
    def reference_ideal(self) -> bool:
        return self.sc.network.reference_loss == 0.0 and self.sc.remote.mode == "all"

    def _link(self, sender: str, receiver: str) -> LinkModel:
        return link_model(self.sc.network, self.sc.seed, sender, receiver, self.steps, self.sc.rates.control_hz,
                          self.beacon_div)

    def _gate(self, robot_id: str) -> np.ndarray:
        return reference_gate(self.sc, robot_id, self.steps)

    def hears_reference(self, robot_id: str, k: int) -> bool:
        """Whether ``robot_id`` hears the remote at step ``k``."""
        g = self.gates(robot_id)
        return bool(g[min(k, len(g) - 1)])

    def extra_age_s(self, k: int, seq: int) -> float:
        """How much older seq is than the beacon step ``k`` uses unimpaired, s (0 with
        ``compensate_latency`` off)."""
        if not self.sc.network.compensate_latency:
            return 0.0
        return (k // self.beacon_div - seq) * self.beacon_div * (1.0 / self.sc.rates.control_hz)


def max_lag_seqs(net: Network, beacon_hz: float) -> int:
    """How many beacons a link's newest usable beacon may trail the newest sent (delay only)."""
    worst = max([net.default.latency_s + net.default.jitter_s]
                + [i.latency_s + i.jitter_s for _, i in net.links])
    return int(math.ceil(worst * beacon_hz)) + 2


def receiver_hook(sc: Scenario, receiver: str) -> Callable[[Beacon], float | None] | None:
    """The real-time link's impairment of the beacons ``receiver`` gets (:class:`comms.link.BeaconLink`'s
    ``impair``): None for a lost beacon, else its delay [s]. None when the network is ideal.

    The model is the same as lockstep's; real time impairs the real traffic at the receiving link (the
    host kernel here has no netem), after the beacon is accepted.
    """
    imp = [Impairment(sc)]
    if imp[0].beacons_ideal:
        return None
    for sender in sc.topology.hears(sc.robot_ids)[receiver]:   # drawn now, not on Zenoh's thread
        imp[0].links(sender, receiver)

    def hook(b: Beacon) -> float | None:
        lm = imp[0].links(b.robot_id, receiver)
        if b.seq >= len(lm.arrival):       # a run longer than drawn for: draw twice as far (same prefix)
            imp[0] = Impairment(sc, 2 * max(imp[0].steps, b.seq * imp[0].beacon_div))
            lm = imp[0].links(b.robot_id, receiver)
        return None if lm.lost(b.seq) else lm.delay_of(b.seq)
    return hook
