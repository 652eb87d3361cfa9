"""The SITL launcher's supervision: a child's death is an event, a restart policy like systemd's, faults on purpose.

- :class:`RestartPolicy`: ``Restart=no|on-failure``, a back-off that doubles with each restart in the
  window (``RestartSec``), and a start limit (``StartLimitBurst`` restarts in ``StartLimitIntervalSec``)
  after which the child stays down.
- :class:`PlantClock`: the plant's clock as the bus shows it: the first car's IMU frames, one per control
  period (t = 0 at the first), counted on a thread. Faults are timed on it, in real time and in lockstep.
- :class:`Supervisor`: starts the children, applies the policy to each death, injects the faults
  (SIGKILL; SIGSTOP then SIGCONT) and keeps the journal of :class:`Event` s the launcher writes to
  its log and to the run's MCAP ``/events`` (``tools/runparts.py``).
"""
from __future__ import annotations

import signal
import sys
import threading
import time
from dataclasses import asdict, dataclass, field
from typing import Callable

from base.faults import Fault

#: how the supervisor names itself in /events (foxglove.Log ``name``)
EVENT_NAME = "launcher"


@dataclass(frozen=True)
class RestartPolicy:
    """When a dead child is started again.

    Parameters
    ----------
    mode : str
        ``no`` (never) or ``on-failure`` (after a non-zero exit code or a signal).
    backoff_s : float
        Delay before the first restart [s]; each further restart in the window waits twice as long.
    burst : int
        At most this many restarts within ``interval_s``; the next death leaves the child down.
    interval_s : float
        The start limit's window [s].
    """

    mode: str = "on-failure"
    backoff_s: float = 0.5
    burst: int = 3
    interval_s: float = 30.0


@dataclass(frozen=True)
class Event:
    """One thing the launcher saw or did, for its log, ``/events`` and ``dualbeacon report``.

    ``kind`` is one of ``fault`` (injected), ``resume`` (a pause ended), ``death``, ``restart``,
    ``down`` (stays down), ``exit`` (a clean exit before the run's end), ``end`` (the run ended early).
    """

    wall_s: float
    t_s: float | None
    kind: str
    name: str
    text: str
    level: str = "INFO"
    asked: bool = False

    def as_dict(self) -> dict[str, object]:
        return asdict(self)


def how_it_ended(code: int) -> str:
    """``killed by SIGKILL`` or ``exited with code 1`` for a Popen-style return code."""
    if code < 0:
        try:
            return f"killed by {signal.Signals(-code).name}"
        except ValueError:
            return f"killed by signal {-code}"
    return f"exited with code {code}"


class PlantClock:
    """The plant's time [s] from the first car's IMU frames on the shared bus, counted on a thread.

    Parameters
    ----------
    bus_cfg : hal.bus.CanConfig
        The run's bus (opened here, filtered to the one IMU id: the kernel drops the rest).
    node_id : int
        The first car's CAN node id.
    control_hz : float
        One IMU frame a control period [Hz].
    """

    def __init__(self, bus_cfg: object, node_id: int, control_hz: float) -> None:
        from hal import codec
        from hal.bus import open_bus

        self.dt = 1.0 / control_hz
        self.frames = 0
        #: called on this thread after each frame (the supervisor injects its faults due then)
        self.on_frame: Callable[[], None] | None = None
        self.first_wall_s: float | None = None
        self._stop = False
        self.bus = open_bus(bus_cfg)  # type: ignore[arg-type]
        imu = codec.MESSAGES[codec.IMU].command
        self.bus.set_filters([((node_id << codec.NODE_SHIFT) | imu, 0x7FF)])
        self._t = threading.Thread(target=self._run, name="plant-clock", daemon=True)
        self._t.start()

    def _run(self) -> None:
        while not self._stop:
            try:
                f = self.bus.recv(0.05)
            except Exception:  # noqa: BLE001 - the bus closed under us at the end
                return
            if f is not None:
                if self.first_wall_s is None:
                    self.first_wall_s = time.time()
                self.frames += 1
                if self.on_frame is not None:
                    try:
                        self.on_frame()
                    except Exception as exc:  # noqa: BLE001 - said, and the launcher's loop goes on
                        print(f"dualbeacon sitl: plant clock: {type(exc).__name__}: {exc}", file=sys.stderr)

    def t_s(self) -> float | None:
        """The plant's time now [s] (the last IMU frame's step), or None before its first frame."""
        return None if self.frames == 0 else (self.frames - 1) * self.dt

    def close(self) -> None:
        self._stop = True
        self._t.join(1.0)
        self.bus.close()


@dataclass
class _Watch:
    """What the supervisor knows of one child."""

    state: str = "running"          # running | paused | waiting (restart due) | down
    restarts: list[float] = field(default_factory=list)   # monotonic times of restarts
    restart_at: float = 0.0
    resume_at: float = 0.0
    asked_kill: str = ""            # the fault that killed it, if one did
    clean: bool = True              # no death that was not asked for


class Supervisor:
    """Start the children, watch them, restart by the policy, inject faults, keep the journal.

    Parameters
    ----------
    children : list of tools.cmd_sitl.Child
        In start order; ``plant`` among them.
    policy : RestartPolicy
    faults : tuple of Fault
        Sorted by time.
    no_restart : dict of str to str
        Children never restarted, with the reason (said once, at their death).
    renew : callable, optional
        ``renew(child, n)`` prepares a child's n-th restart (new log, the recorder's new part file).
    end_s : float
        The run's duration on the plant's clock [s] (a clean exit at its end is no event).
    lockstep : bool
        A lockstep run: the plant's timeout after a firmware killed on purpose is that fault's consequence.
    """

    def __init__(self, children: list, policy: RestartPolicy, faults: tuple[Fault, ...] = (),
                 no_restart: dict[str, str] | None = None, renew: Callable[[object, int], None] | None = None,
                 *, end_s: float = float("inf"), lockstep: bool = False) -> None:
        self.children = children
        self.by = {c.name: c for c in children}
        self.policy = policy
        self.pending = list(faults)
        self.no_restart = no_restart or {}
        self.renew = renew
        self.watch = {c.name: _Watch() for c in children}
        self.events: list[Event] = []
        self.env: dict[str, str] = {}
        self.fork = False
        self._clock: PlantClock | None = None
        self._lock = threading.Lock()   # the clock's thread injects faults; the launcher's polls
        self.end_s, self.lockstep = end_s, lockstep
        self.killed: list[str] = []     # the firmwares a fault killed
        self.failed_at_start = None     # the child whose death before the plant's first step ends the run

    @property
    def clock(self) -> PlantClock | None:
        return self._clock

    @clock.setter
    def clock(self, clock: PlantClock | None) -> None:
        """Time the faults on ``clock``: each is injected on its thread, at the first frame at or past its time."""
        self._clock = clock
        if clock is not None:
            clock.on_frame = self._on_frame

    def _on_frame(self) -> None:
        if self.pending:
            with self._lock:
                self._inject_due(time.monotonic())

    # -- journal ----------------------------------------------------------------
    def now_s(self) -> float | None:
        return self.clock.t_s() if self.clock is not None else None

    def event(self, kind: str, name: str, text: str, level: str = "INFO", asked: bool = False) -> Event:
        t = self.now_s()
        e = Event(time.time(), t, kind, name, text, level, asked)
        self.events.append(e)
        at = f"t = {t:.2f} s" if t is not None else "before the plant's start"
        print(f"dualbeacon sitl: [{at}] {text}", file=sys.stderr, flush=True)
        return e

    # -- life cycle ---------------------------------------------------------------
    def start(self, env: dict[str, str], fork: bool = False) -> None:
        self.env, self.fork = env, fork
        for c in self.children:
            c.start(env, fork)

    def running(self, name: str) -> bool:
        c = self.by.get(name)
        return c is not None and c.proc is not None and c.proc.poll() is None

    def poll(self) -> str | None:
        """Handle what happened since the last call; the run's end or None.

        Returns ``"done"`` (the plant ran its duration), ``"died"`` (the plant died), ``"start-failed"``
        (a child died before the plant's first step: :attr:`failed_at_start`), or None (the run goes on).
        """
        with self._lock:
            return self._poll(time.monotonic())

    def _poll(self, now: float) -> str | None:
        self._inject_due(now)
        for c in self.children:
            w = self.watch[c.name]
            if w.state == "paused" and now >= w.resume_at:
                c.signal(signal.SIGCONT)
                w.state = "running"
                self.event("resume", c.name, f"{c.name} continued (SIGCONT)", asked=True)
            if w.state in ("running", "paused") and c.proc is not None and c.proc.poll() is not None:
                end = self._death(c, w, now)
                if end:
                    return end
            if w.state == "waiting" and now >= w.restart_at:
                self._restart(c, w, now)
        return None

    def _inject_due(self, now: float) -> None:
        t = self.now_s()
        while self.pending and t is not None and self.pending[0].t_s <= t + 1e-9:
            f = self.pending.pop(0)
            c, w = self.by.get(f.target), self.watch.get(f.target)
            if c is None or w is None or w.state not in ("running", "paused") or not self.running(f.target):
                self.event("fault", f.target, f"fault {f.describe()} not injected: {f.target} is not running",
                           "WARNING", asked=True)
                continue
            if f.action == "kill":
                w.asked_kill = f.where
                self.event("fault", f.target, f"fault: SIGKILL to {f.target} ({f.where})", "WARNING", asked=True)
                c.signal(signal.SIGKILL)
            else:
                self.event("fault", f.target, f"fault: SIGSTOP to {f.target} for {f.duration_s:g} s ({f.where})",
                           "WARNING", asked=True)
                c.signal(signal.SIGSTOP)
                w.state, w.resume_at = "paused", now + f.duration_s

    def _death(self, c, w: _Watch, now: float) -> str | None:
        code = c.proc.returncode
        if w.state == "paused":          # killed while stopped: it gets no SIGCONT any more
            w.state = "running"
        asked = bool(w.asked_kill) and code == -signal.SIGKILL
        why = f" (asked for: {w.asked_kill})" if asked else ""
        w.asked_kill = ""
        if asked and c.name.startswith("firmware-"):
            self.killed.append(c.name)
        starting = self.clock is not None and self.now_s() is None and not asked
        if not asked and self.lockstep_consequence(code):
            # lockstep steps only with every car's command and beacon: once a firmware is killed on purpose,
            # the plant's and the other firmwares' bounded waits time out, and each exits with an error
            asked, why = True, f" (its lockstep wait timed out: {', '.join(self._asked_deaths())} was killed on purpose)"
        if c.name == "plant":
            if code == 0:
                w.state = "down"
                return "done"
            if starting:
                w.clean, self.failed_at_start = False, c
                return "start-failed"
            w.clean = w.clean and asked
            self.event("death", c.name, f"plant {how_it_ended(code)}{why}: without the plant there are no cars, "
                       "so the run ends here", "WARNING" if asked else "ERROR", asked)
            w.state = "down"
            return "died"
        if code == 0:                    # its own end (e.g. the plant's last step passed): not a death
            w.state = "down"
            t = self.now_s()
            if t is None or t < self.end_s - 0.05:
                self.event("exit", c.name, f"{c.name} exited cleanly (code 0) before the run's end; not restarted")
            return None
        if not asked:
            w.clean = False
        if starting:                     # before the plant's first step: a start-up failure, not a fault to ride out
            self.failed_at_start = c
            return "start-failed"
        level = "WARNING" if asked else "ERROR"
        self.event("death", c.name, f"{c.name} {how_it_ended(code)}{why}", level, asked)
        if not asked or code > 0:
            print(f"dualbeacon sitl: end of {c.log_path}:\n{c.tail()}", file=sys.stderr, flush=True)
        p = self.policy
        recent = [t for t in w.restarts if now - t < p.interval_s]
        if p.mode == "no":
            reason = "--restart no"
        elif c.name in self.no_restart:
            reason = self.no_restart[c.name]
        elif len(recent) >= p.burst:
            reason = f"start limit hit: {len(recent)} restarts within {p.interval_s:g} s"
        else:
            w.state, w.restart_at = "waiting", now + p.backoff_s * 2 ** len(recent)
            self.event("restart-due", c.name, f"{c.name}: restart in {w.restart_at - now:.2f} s "
                       f"(restart {len(recent) + 1} of at most {p.burst} in {p.interval_s:g} s)")
            return None
        w.state = "down"
        self.event("down", c.name, f"{c.name} stays down: {reason}", "WARNING", asked)
        return None

    def _asked_deaths(self) -> list[str]:
        return list(self.killed)

    def lockstep_consequence(self, code: int | None) -> bool:
        """True for an error exit (not a signal) in lockstep once a fault killed a firmware: a bounded
        lockstep wait (for its commands or beacons) that timed out, the fault's consequence."""
        return self.lockstep and bool(self.killed) and code is not None and code > 0

    def _restart(self, c, w: _Watch, now: float) -> None:
        w.restarts.append(now)
        n = len(w.restarts)
        if c.log is not None:
            c.log.close()
        if self.renew is not None:
            self.renew(c, n)
        c.start(self.env, self.fork)
        w.state = "running"
        self.event("restart", c.name, f"{c.name} restarted (restart {n}; pid {c.proc.pid}, log {c.log_path.name})")

    # -- the end ----------------------------------------------------------------------
    def stop_all(self, order: list[str], grace_s: float) -> dict[str, int | None]:
        """SIGCONT what is paused, then SIGTERM (the recorder SIGINT) in ``order``, wait, SIGKILL stragglers.

        Returns the exit codes of the children that were still running (the others' deaths are events).
        """
        with self._lock:
            if self.pending:
                self.event("fault", "launcher", f"{len(self.pending)} fault(s) not injected: the run ended first",
                           "WARNING", asked=True)
            self.pending = []           # none from the clock's thread while the children are stopped
        codes: dict[str, int | None] = {}
        for n in order:
            c, w = self.by.get(n), self.watch.get(n)
            if c is None or w is None:
                continue
            if w.state == "paused":
                c.signal(signal.SIGCONT)
                w.state = "running"
            if not self.running(n):
                continue
            c.signal(signal.SIGINT if n == "recorder" else signal.SIGTERM)
            codes[n] = c.wait(grace_s)
        for c in self.children:
            if c.log is not None and not c.log.closed:
                c.log.close()
        return codes

    def unasked_failures(self) -> list[str]:
        """The children that died without a fault asking for it."""
        return [n for n, w in self.watch.items() if not w.clean]
