"""The in-process runner's beacon and reference hand-over under the scenario's network conditions.

Each car's published beacons are kept by seq; step k gives each car, per neighbour, the newest beacon
:mod:`comms.impair` says has arrived, carried forward by its extra age when ``compensate_latency`` is
on (:func:`firmware_py.inputs.predict_position`, the lockstep firmware's same arithmetic), and
weighs it 0 when stale. It also measures what each link delivered and how late.
"""
from __future__ import annotations

import numpy as np

from base.config import Scenario
from comms.impair import STALE_PERIODS, Impairment
from firmware_py.inputs import MAX_BEACON_AGE_S


class Handover:
    """Beacons by seq and the impairment model of one run.

    Parameters
    ----------
    sc : Scenario
    idx, mask : ndarray, shape (N, M)
        Padded neighbour lists (:func:`tools.simulate.neighbour_index`).
    x0, v0 : ndarray, shape (N,)
        The start observer states (seq 0).
    steps : int
        Control steps of the run.
    """

    def __init__(self, sc: Scenario, idx: np.ndarray, mask: np.ndarray, x0: np.ndarray, v0: np.ndarray,
                 steps: int) -> None:
        self.imp = Impairment(sc, steps)
        self.div, self.dt, self.steps = self.imp.beacon_div, 1.0 / sc.rates.control_hz, steps
        self.idx, self.mask = idx, mask
        ids = sc.robot_ids
        n, m = idx.shape
        s_max = steps // self.div + 1
        self.hx, self.hv, self.hon = np.zeros((s_max + 1, n)), np.zeros((s_max + 1, n)), np.zeros((s_max + 1, n))
        self.hx[0], self.hv[0], self.hon[0] = x0, v0, 1.0
        self.models = [[self.imp.links(ids[idx[i, j]], ids[i]) if mask[i, j] else None for j in range(m)]
                       for i in range(n)]
        self.newest = np.full((n, m, steps + 1), -1, dtype=np.int64)
        self.arrival = np.full((n, m, s_max + 1), -1, dtype=np.int64)
        for i in range(n):
            for j in range(m):
                lm = self.models[i][j]
                if lm is not None:
                    self.newest[i, j] = lm.newest[:steps + 1]
                    self.arrival[i, j] = lm.arrival[:s_max + 1]
        self.gate = np.array([self.imp.gates(r)[:steps + 1] for r in ids], dtype=float)
        self.compensate = sc.network.compensate_latency
        self.rows = np.arange(n)[:, None]
        self.cols = np.arange(m)[None, :]
        self.seen = np.full((n, m), -1, dtype=np.int64)       # the newest seq each slot has used
        self.used = np.zeros((n, m))                          # distinct seqs each slot has used
        self.delay_sum = np.zeros((n, m))                     # their first-use delay, s
        self.age_sum = np.zeros((n, m))                       # the age of the beacon used, summed over steps
        self.age_max = np.zeros((n, m))

    def publish(self, seq: int, x: np.ndarray, v: np.ndarray, on: np.ndarray) -> None:
        """Keep every car's beacon of ``seq``."""
        if seq < len(self.hx):
            self.hx[seq], self.hv[seq], self.hon[seq] = x, v, on

    def neighbours(self, k: int) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
        """(positions [m], speeds [m/s], weights) of each car's neighbours at step ``k``, shape (N, M)."""
        s = self.newest[:, :, k]
        sc_ = np.maximum(s, 0)
        arr = self.arrival[self.rows, self.cols, sc_]
        fresh = (s >= 0) & (k - arr <= STALE_PERIODS * self.div)
        x, v, on = self.hx[sc_, self.idx], self.hv[sc_, self.idx], self.hon[sc_, self.idx]
        if self.compensate:
            age = np.minimum(np.maximum((k // self.div - sc_) * self.div * self.dt, 0.0), MAX_BEACON_AGE_S)
            x = x + v * age
        new = fresh & (s > self.seen)
        self.used += new
        self.delay_sum += np.where(new, (k - sc_ * self.div) * self.dt, 0.0)
        self.seen = np.where(new, s, self.seen)
        age_now = np.where(fresh, (k - sc_ * self.div) * self.dt, 0.0)
        self.age_sum += age_now
        self.age_max = np.maximum(self.age_max, age_now)
        return x, v, self.mask * on * fresh

    def reference_weight(self, hears_ref: np.ndarray, k: int) -> np.ndarray:
        """Each car's reference weight at step ``k``: in ``reference_to``, reached and not lost."""
        return hears_ref * self.gate[:, k]

    def stats(self, ids: list[str]) -> dict[str, np.ndarray]:
        """What each link delivered: ``link_from``/``link_to`` (ids), ``link_sent`` (seqs sent in the run),
        ``link_used`` (distinct seqs the receiver used), ``link_delay_mean_s`` (their first use after the
        send), ``link_age_mean_s``/``link_age_max_s`` (the age of the beacon in use, over the steps)."""
        sent = self.steps // self.div + 1
        fr, to, used, delay, age, amax = [], [], [], [], [], []
        for i in range(self.idx.shape[0]):
            for j in range(self.idx.shape[1]):
                if self.mask[i, j]:
                    fr.append(ids[self.idx[i, j]])
                    to.append(ids[i])
                    used.append(self.used[i, j])
                    delay.append(self.delay_sum[i, j] / max(self.used[i, j], 1))
                    age.append(self.age_sum[i, j] / max(self.steps, 1))
                    amax.append(self.age_max[i, j])
        return {"link_from": np.array(fr), "link_to": np.array(to), "link_sent": np.full(len(fr), sent),
                "link_used": np.array(used), "link_delay_mean_s": np.array(delay),
                "link_age_mean_s": np.array(age), "link_age_max_s": np.array(amax)}


def network_summary(sc: Scenario, res: dict[str, np.ndarray]) -> list[dict[str, object]]:
    """Per link, the measured delivery and age beside the configuration (``summary.json``'s ``network``).

    ``delivered_share`` is the share of the beacons sent in the run that the receiver used;
    ``first_use_delay_mean_s`` how long after its send a beacon was first used (whole control periods);
    ``age_mean_s`` / ``age_max_s`` the age of the beacon in use over the run (its nominal part included:
    up to one beacon period unimpaired).
    """
    out: list[dict[str, object]] = []
    for i, (fr, to) in enumerate(zip(res["link_from"], res["link_to"])):
        imp = sc.network.link(str(fr), str(to))
        out.append({"from": str(fr), "to": str(to), "configured_loss": imp.beacon_loss,
                    "configured_delay_mean_s": imp.latency_s + imp.jitter_s / 2,
                    "outages": sc.network.outages_of(str(fr), str(to)),
                    "sent": int(res["link_sent"][i]), "delivered_share": float(res["link_used"][i] / res["link_sent"][i]),
                    "first_use_delay_mean_s": float(res["link_delay_mean_s"][i]),
                    "age_mean_s": float(res["link_age_mean_s"][i]), "age_max_s": float(res["link_age_max_s"][i])})
    return out
