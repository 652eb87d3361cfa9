"""``dualbeacon remote``: the remote-control reference, and the pure functions around it.

- :class:`ReferenceScript`: the scenario's piecewise-constant speed profile
  as (x_r, v_r) at time t, numpy-friendly. The in-process simulator uses the
  same function.
- :class:`ReferenceIntegrator`: receiver side. Integrates the last received
  :class:`comms.messages.Reference` forward between aperiodic updates.
- :func:`main`: publishes the reference over Zenoh, scripted (an update on
  every speed change plus a jittered keep-alive every 0.2-0.5 s from a seeded
  RNG) or interactive from the keyboard (``+``/``-`` speed up/down by
  0.1 m/s, space or ``s`` stop, ``q`` quit).
"""
from __future__ import annotations

import argparse
import bisect
import contextlib
import os
import random
import select
import sys
import threading
import time
from collections.abc import Iterator, Sequence
from typing import Any

import numpy as np

from comms import messages as msg
from comms.messages import Reference

#: Keep-alive interval bounds of the scripted and interactive remote [s].
KEEPALIVE_S = (0.2, 0.5)
#: Speed step of the interactive remote [m/s].
SPEED_STEP_M_S = 0.1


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


# ------------------------------------------------------------------- the command

def add_arguments(parser: argparse.ArgumentParser) -> None:
    """Arguments of ``dualbeacon remote``."""
    parser.add_argument("--scenario", required=True, help="scenario YAML (reference, fleet, zenoh block)")
    parser.add_argument("--interactive", action="store_true",
                        help="drive from the keyboard: + / - speed, space or s stop, q quit")
    parser.add_argument("--zenoh-listen", action="append", default=None, metavar="ENDPOINT",
                        help="listen endpoint, e.g. tcp/127.0.0.1:7600 (repeatable; default: scenario's)")
    parser.add_argument("--zenoh-connect", action="append", default=None, metavar="ENDPOINT",
                        help="connect endpoint (repeatable; default: scenario's)")
    parser.add_argument("--zenoh-mode", choices=("peer", "client"), default=None, help="default: scenario's or peer")
    parser.add_argument("--fleet", default=None, help="fleet name (default: scenario's)")
    parser.add_argument("--duration", type=float, default=None, help="scripted run length [s] (default: scenario's)")
    parser.add_argument("--seed", type=int, default=None, help="keep-alive jitter seed (default: scenario's)")
    parser.add_argument("--lockstep", action="store_true",
                        help="lockstep SITL: send the whole schedule ahead, stamped in simulated time, and again "
                             "whenever a car appears; run until stopped")
    parser.add_argument("--wait-peer", default=None, metavar="NAME",
                        help="start the scripted profile when this liveliness token appears (the SITL passes "
                             "'plant': t = 0 is the plant's step 0)")
    from comms import security  # issue 22: --keys DIR | --insecure

    security.add_arguments(parser)
    parser.add_argument("--start-delay", type=float, default=0.0,
                        help="wait this long [s] after the session opens before t = 0 (lets peers connect)")


class _Publisher:
    """Owns a session and a reference publisher; stamps seq and timestamp."""

    def __init__(self, cfg: Any, fleet: str, guard: Any = None) -> None:
        import zenoh

        from comms.session import open_session

        self.session = open_session(cfg)
        self.pub = self.session.declare_publisher(msg.reference_key(fleet), express=True,
                                                  congestion_control=zenoh.CongestionControl.DROP,
                                                  priority=zenoh.Priority.REAL_TIME)
        self.seq = 0
        self.sent = 0
        self.key = msg.reference_key(fleet)
        self.guard = guard  # security hook (issue 22): comms.auth.Guard signing each reference, or None

    def send(self, x_m: float, v_m_s: float, timestamp_s: float | None = None) -> Reference:
        ref = Reference(time.time() if timestamp_s is None else float(timestamp_s), self.seq, float(x_m),
                        float(v_m_s), 0.0)
        payload = msg.encode_reference(ref)
        self.pub.put(payload if self.guard is None else self.guard.sign(self.key, payload))
        self.seq += 1
        self.sent += 1
        return ref

    def close(self) -> None:
        with contextlib.suppress(Exception):
            self.pub.undeclare()
        with contextlib.suppress(Exception):
            self.session.close()


def _sleep_until(t_mono: float) -> None:
    d = t_mono - time.monotonic()
    if d > 0:
        time.sleep(d)


def run_scripted(pub: _Publisher, script: ReferenceScript, duration_s: float, seed: int) -> int:
    """Send the scripted profile in real time. Returns the number of updates sent."""
    t0 = time.monotonic()
    for t in scripted_updates(script, duration_s, seed):
        _sleep_until(t0 + t)
        x, v = script(t)
        pub.send(x, v)
    return pub.sent


def lockstep_schedule(script: ReferenceScript, duration_s: float) -> list[tuple[float, float, float]]:
    """(t_s, x_r, v_r) at t = 0 and at every speed change up to ``duration_s``: the lockstep schedule."""
    times = sorted({0.0, *(t for t in script.change_times_s if 0.0 <= t <= duration_s)})
    return [(t, *script(t)) for t in times]


def run_lockstep(pub: _Publisher, script: ReferenceScript, duration_s: float, fleet: str,
                 stop: "threading.Event") -> int:
    """Send the schedule stamped in simulated time; re-send it whenever a car's liveliness token appears.

    Receivers keep the updates and use, at simulated time t, the latest one stamped at or before t
    (:meth:`comms.link.BeaconLink.reference_at`), so the result does not depend on arrival times.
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


@contextlib.contextmanager
def _raw_stdin() -> Iterator[None]:
    """Terminal in cbreak mode when stdin is a tty; otherwise nothing."""
    if not sys.stdin.isatty():
        yield
        return
    import termios
    import tty

    fd = sys.stdin.fileno()
    old = termios.tcgetattr(fd)
    try:
        tty.setcbreak(fd)
        yield
    finally:
        termios.tcsetattr(fd, termios.TCSADRAIN, old)


def apply_key(key: str, v_m_s: float, v_max_m_s: float) -> tuple[float, bool]:
    """Pure keyboard handling: (new speed [m/s], quit?)."""
    if key == "+" or key == "=":
        return min(v_m_s + SPEED_STEP_M_S, v_max_m_s), False
    if key == "-" or key == "_":
        return max(v_m_s - SPEED_STEP_M_S, -v_max_m_s), False
    if key in (" ", "s", "S"):
        return 0.0, False
    if key in ("q", "Q", "\x04"):
        return v_m_s, True
    return v_m_s, False


def run_interactive(pub: _Publisher, v_max_m_s: float, seed: int) -> int:
    """Keyboard remote; integrates its own position. Returns the number of updates sent."""
    rng = random.Random(seed)
    x, v = 0.0, 0.0
    t_last = time.monotonic()
    pub.send(x, v)
    next_keepalive = t_last + rng.uniform(*KEEPALIVE_S)
    fd = sys.stdin.fileno()
    with _raw_stdin():
        while True:
            timeout = max(0.0, next_keepalive - time.monotonic())
            ready, _, _ = select.select([fd], [], [], timeout)
            now = time.monotonic()
            x += v * (now - t_last)
            t_last = now
            quit_ = False
            if ready:
                data = os.read(fd, 64).decode("utf-8", "replace")
                if not data:  # EOF
                    quit_ = True
                for ch in data:
                    v_new, q = apply_key(ch, v, v_max_m_s)
                    quit_ = quit_ or q
                    if v_new != v:
                        v = round(v_new, 10)
                        pub.send(x, v)
                        next_keepalive = now + rng.uniform(*KEEPALIVE_S)
                    if q:
                        break
            if quit_:
                pub.send(x, 0.0)  # leave the fleet stopped, not coasting
                return pub.sent
            if now >= next_keepalive:
                pub.send(x, v)
                next_keepalive = now + rng.uniform(*KEEPALIVE_S)


def _load(path: str) -> Any:
    from base.config import load_scenario

    return load_scenario(path)


def main(args: argparse.Namespace) -> int:
    """Run ``dualbeacon remote``. Returns the exit status (0)."""
    from comms.session import ZenohConfig

    sc = _load(args.scenario)
    fleet = args.fleet or getattr(sc, "fleet", "fleet0")
    cfg = ZenohConfig.from_dict(getattr(sc, "zenoh", None) or {}, listen=args.zenoh_listen,
                                connect=args.zenoh_connect, mode=args.zenoh_mode)
    seed = args.seed if args.seed is not None else int(getattr(sc, "seed", 0) or 0)
    from comms import security  # security hook (issue 22): TLS + ACL, references signed with Ed25519

    sec = security.for_member(getattr(args, "keys", None), "remote", fleet, sc.topology.hears(sc.robot_ids),
                              sc.topology.reference_to, [], who="remote")
    pub = _Publisher(sec.apply(cfg) if sec else cfg, fleet, guard=sec.guard if sec else None)
    try:
        if args.wait_peer and not args.lockstep:
            from comms.session import wait_for_token

            wait_for_token(pub.session, msg.alive_key(fleet, args.wait_peer), 120.0)
        if args.start_delay > 0:
            time.sleep(args.start_delay)
        if args.lockstep:
            import signal

            stop = threading.Event()
            for sig in (signal.SIGINT, signal.SIGTERM):
                signal.signal(sig, lambda *_: stop.set())
            ref = sc.reference
            duration = args.duration if args.duration is not None else float(sc.duration_s)
            run_lockstep(pub, ReferenceScript(ref.velocity, getattr(ref, "x0_m", 0.0)), duration, fleet, stop)
        elif args.interactive:
            v_max = float(getattr(getattr(sc, "limits", None), "v_max_m_s", 1.0))
            run_interactive(pub, v_max, seed)
        else:
            ref = sc.reference
            script = ReferenceScript(ref.velocity, getattr(ref, "x0_m", 0.0))
            duration = args.duration if args.duration is not None else float(sc.duration_s)
            run_scripted(pub, script, duration, seed)
            time.sleep(0.05)  # let the last update leave before the session closes
    finally:
        pub.close()
    return 0
