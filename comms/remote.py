"""The remote-control reference: its script, its schedule, its publisher, and the receiver's integrator.

- :class:`ReferenceScript`: the scenario's piecewise-constant speed profile as (x_r, v_r) at
  time t, numpy-friendly; the in-process simulator uses the same function.
- :func:`scripted_updates`, :func:`lockstep_schedule`: when the remote sends (pure).
- :class:`ReferencePublisher`, :func:`run_scripted`, :func:`run_lockstep`: sending over Zenoh.
- :class:`ReferenceIntegrator`, :func:`integrate_reference`: the receiver's reference between
  aperiodic updates.

The ``dualbeacon remote`` command (arguments, keyboard mode) is :mod:`tools.cmd_remote`.
"""
from __future__ import annotations

import bisect
import contextlib
import random
import threading
import time
from collections.abc import Sequence
from typing import TYPE_CHECKING, Any

import numpy as np

from base.realtime import sleep_until
from comms import messages as msg
from comms.messages import Reference

if TYPE_CHECKING:
    from comms.session import ZenohConfig

#: Keep-alive interval bounds of the remote [s]: a silent remote is noticed by the cars' reference timeout.
KEEPALIVE_S = (0.2, 0.5)


class ReferenceScript:
    """A piecewise-constant speed profile and its integral.

    Parameters
    ----------
    profile : sequence of (t_start_s, v_m_s)
        Speed ``v_m_s`` from ``t_start_s`` on; start times >= 0 and strictly
        increasing. Before the first start time the speed is 0, and for
        t < 0 the reference stands at ``x0_m``.
    x0_m : float, optional
        x_r(0) [m] (default 0).

    Examples
    --------
    >>> s = ReferenceScript([(0.0, 0.5), (10.0, -0.5)])
    >>> s(12.0)
    (4.0, -0.5)
    """

    def __init__(self, profile: Sequence[Sequence[float]], x0_m: float = 0.0) -> None:
        if len(profile) == 0:
            profile = [(0.0, 0.0)]
        t = np.array([float(p[0]) for p in profile])
        v = np.array([float(p[1]) for p in profile])
        if np.any(np.diff(t) <= 0) or not np.all(np.isfinite(t)) or not np.all(np.isfinite(v)) or t[0] < 0:
            raise ValueError("profile start times must be finite, >= 0 and strictly increasing: "
                             f"{[tuple(p) for p in profile]}")
        if t[0] > 0.0:  # speed 0 from t = 0 until the first segment
            t, v = np.concatenate([[0.0], t]), np.concatenate([[0.0], v])
        self.x0_m = float(x0_m)
        self._t, self._v = t, v
        # x_r at each breakpoint, integrating from x_r(0) = x0_m.
        self._x = self.x0_m + np.concatenate([[0.0], np.cumsum(v[:-1] * np.diff(t))])

    @property
    def change_times_s(self) -> list[float]:
        """Times at which the speed changes [s] (>= 0)."""
        return [float(t) for t in self._t]

    def __call__(self, t_s: float | np.ndarray) -> tuple[Any, Any]:
        """(x_r [m], v_r [m/s]) at ``t_s`` [s]; arrays in, arrays out."""
        t = np.asarray(t_s, dtype=np.float64)
        i = np.clip(np.searchsorted(self._t, t, side="right") - 1, 0, len(self._t) - 1)
        v = np.where(t < 0.0, 0.0, self._v[i])
        x = np.where(t < 0.0, self.x0_m, self._x[i] + self._v[i] * (t - self._t[i]))
        if np.ndim(t) == 0:
            return float(x), float(v)
        return x, v

    def velocity(self, t_s: float) -> float:
        """v_r [m/s] at ``t_s``."""
        return self(t_s)[1]


class ReferenceIntegrator:
    """Receiver side: the reference between aperiodic updates.

    Pure: time is passed in. By default the last update is anchored at its
    *receive* time (the receiver's clock), so the two clocks need not agree;
    the error is v_r times the latency (about 0.5 m/s x 0.1 ms = 50 um on a
    LAN). With ``anchor="sender"`` it is anchored at the message's
    ``timestamp_s`` (needs a shared clock, e.g. one host or PTP).

    Parameters
    ----------
    anchor : {"receive", "sender"}
        Which time the update's (x_m, v_m_s) belong to.
    max_horizon_s : float or None
        Integrate at most this far past the update [s] (None: no bound).
        The link's reference timeout normally drops a silent remote first.
    """

    def __init__(self, anchor: str = "receive", max_horizon_s: float | None = None) -> None:
        if anchor not in ("receive", "sender"):
            raise ValueError(f"anchor {anchor!r}: expected 'receive' or 'sender'")
        self.anchor = anchor
        self.max_horizon_s = max_horizon_s
        self._ref: Reference | None = None
        self._t0 = 0.0

    @property
    def last(self) -> Reference | None:
        """The update in use."""
        return self._ref

    def update(self, ref: Reference, rx_s: float) -> bool:
        """Take a new update; older or repeated sequence numbers are ignored.

        Parameters
        ----------
        ref : Reference
            The received update.
        rx_s : float
            Its receive time on the receiver's clock [s].

        Returns
        -------
        bool
            Whether it was taken.
        """
        if self._ref is not None and ref.seq <= self._ref.seq:
            return False
        self._ref = ref
        self._t0 = float(rx_s) if self.anchor == "receive" else float(ref.timestamp_s)
        return True

    def reset(self) -> None:
        """Forget the update (e.g. the remote restarted)."""
        self._ref = None

    def at(self, now_s: float) -> tuple[float, float] | None:
        """(x_r [m], v_r [m/s]) at ``now_s``, or None before the first update.

        ``now_s`` is on the receiver's clock (``anchor="receive"``) or the
        sender's (``anchor="sender"``).
        """
        return None if self._ref is None else integrate_reference(self._ref, now_s - self._t0, self.max_horizon_s)


def integrate_reference(ref: Reference, dt_s: float, max_horizon_s: float | None = None) -> tuple[float, float]:
    """Integrate a reference forward by ``dt_s`` [s] at constant acceleration.

    Returns
    -------
    tuple of float
        (x_r [m], v_r [m/s]). Negative ``dt_s`` is taken as 0.
    """
    dt = max(0.0, float(dt_s))
    if max_horizon_s is not None:
        dt = min(dt, max_horizon_s)
    a = ref.a_m_s2
    return ref.x_m + ref.v_m_s * dt + 0.5 * a * dt * dt, ref.v_m_s + a * dt


# ------------------------------------------------------------------- scheduling (pure)

def scripted_updates(script: ReferenceScript, duration_s: float, seed: int = 0,
                     keepalive_s: tuple[float, float] = KEEPALIVE_S) -> list[float]:
    """Times [s] at which the scripted remote sends: t = 0, every speed change, and jittered keep-alives.

    Parameters
    ----------
    script : ReferenceScript
        The profile.
    duration_s : float
        Last send time bound [s].
    seed : int
        Seed of the keep-alive jitter.
    keepalive_s : (float, float)
        Keep-alive interval drawn uniformly from this range [s].

    Returns
    -------
    list of float
        Sorted send times in [0, duration_s].
    """
    rng = random.Random(seed)
    changes = [t for t in script.change_times_s if 0.0 <= t <= duration_s]
    out: list[float] = []
    t = 0.0
    while t <= duration_s:
        out.append(t)
        nxt = t + rng.uniform(*keepalive_s)
        j = bisect.bisect_right(changes, t)
        if j < len(changes) and changes[j] < nxt:
            nxt = changes[j]  # a change resets the keep-alive timer
        t = nxt
    return out


def lockstep_schedule(script: ReferenceScript, duration_s: float) -> list[tuple[float, float, float]]:
    """(t_s, x_r, v_r) at t = 0 and at every speed change up to ``duration_s``: the lockstep schedule."""
    times = sorted({0.0, *(t for t in script.change_times_s if 0.0 <= t <= duration_s)})
    return [(t, *script(t)) for t in times]


class ReferencePublisher:
    """A Zenoh session and the fleet's reference publisher; stamps each update's seq and timestamp.

    Parameters
    ----------
    cfg : ZenohConfig
        The session to open (owned: :meth:`close` closes it).
    fleet : str
        Fleet name (key prefix).
    guard : comms.auth.Guard, optional
        Signs each update (the remote's Ed25519 key); None sends them unsigned.

    Raises
    ------
    CommsError
        When the session cannot be opened.
    """

    def __init__(self, cfg: ZenohConfig, fleet: str, guard: Any = None) -> None:
        import zenoh  # here, not at the top: the in-process simulator uses this module without Zenoh

        from comms.session import open_session

        self.session = open_session(cfg)
        self.pub = self.session.declare_publisher(msg.reference_key(fleet), express=True,
                                                  congestion_control=zenoh.CongestionControl.DROP,
                                                  priority=zenoh.Priority.REAL_TIME)
        self.seq = 0
        self.sent = 0
        self.key = msg.reference_key(fleet)
        self.guard = guard

    def send(self, x_m: float, v_m_s: float, timestamp_s: float | None = None) -> Reference:
        """Publish one update: x_r [m], v_r [m/s], stamped ``timestamp_s`` [s] (default: wall clock now)."""
        ref = Reference(time.time() if timestamp_s is None else float(timestamp_s), self.seq, float(x_m),
                        float(v_m_s), 0.0)
        payload = msg.encode_reference(ref)
        self.pub.put(payload if self.guard is None else self.guard.sign(self.key, payload))
        self.seq += 1
        self.sent += 1
        return ref

    def close(self) -> None:
        """Undeclare the publisher and close the session (never raises)."""
        with contextlib.suppress(Exception):
            self.pub.undeclare()
        with contextlib.suppress(Exception):
            self.session.close()


def run_scripted(pub: ReferencePublisher, script: ReferenceScript, duration_s: float, seed: int) -> int:
    """Send the scripted profile in real time. Returns the number of updates sent."""
    t0 = time.monotonic()
    for t in scripted_updates(script, duration_s, seed):
        sleep_until(t0 + t)
        x, v = script(t)
        pub.send(x, v)
    return pub.sent


def run_lockstep(pub: ReferencePublisher, script: ReferenceScript, duration_s: float, fleet: str,
                 stop: threading.Event) -> int:
    """Send the schedule stamped in simulated time; re-send it whenever a car's liveliness token appears.

    Receivers keep the updates and use, at simulated time t, the latest one stamped at or before t
    (:meth:`comms.link.BeaconLink.reference_at`), so the result does not depend on arrival times.

    Parameters
    ----------
    pub : ReferencePublisher
        Where to send.
    script : ReferenceScript
        The profile.
    duration_s : float
        Schedule horizon [s] of simulated time.
    fleet : str
        Fleet name (whose liveliness tokens trigger a re-send).
    stop : threading.Event
        Set to end the loop.

    Returns
    -------
    int
        Updates sent.
    """
    import zenoh

    sched = lockstep_schedule(script, duration_s)
    resend = threading.Event()

    def on_alive(sample: Any) -> None:
        if sample.kind == zenoh.SampleKind.PUT:
            resend.set()

    sub = pub.session.liveliness().declare_subscriber(msg.alive_wildcard(fleet), on_alive, history=True)
    try:
        resend.set()
        while not stop.is_set():
            if resend.wait(0.1):
                resend.clear()
                for t, x, v in sched:
                    pub.send(x, v, timestamp_s=t)
    finally:
        with contextlib.suppress(Exception):
            sub.undeclare()
    return pub.sent
