"""The timer loop's deadlines: phase-locked on the sensor stream, spun at the end, overruns skipped.

A :class:`Deadline` is the next cycle's send time. The core steps :data:`COMPUTE_LEAD_S` before it
(:meth:`Deadline.sleep_to_step`), the encoded command waits for it (:meth:`Deadline.sleep_to_send`,
its last ``spin_s`` spun), and :meth:`Deadline.advance` moves it one period on, skipping every period
a late cycle has already missed rather than bursting through them.
"""
from __future__ import annotations

import time
from typing import Protocol

#: Each due sensor set's arrival moves the deadlines by this share of its phase error (as a
#: phase-locked loop), the error clipped to PHASE_CLIP_S: it follows a drift of up to 1000 ppm.
PHASE_GAIN = 0.01
PHASE_CLIP_S = 0.0005
#: The core steps this long (wall time) before each deadline, on the set that arrived by then, and the
#: encoded command waits for the deadline. More than a cold step takes at p99 (0.4-0.6 ms on a 2-core
#: VM), less than the launcher's 1.2 ms stagger of the cars' phases, so a car's step does not run into
#: the previous car's deadline.
COMPUTE_LEAD_S = 0.0009
#: The last this long before a deadline is spun, not slept: a sleeping vCPU's timer wake-up comes
#: 0.2-0.5 ms late at p99; awake, the send leaves on time. The spin holds the GIL (the Zenoh threads
#: wait at most this long).
SPIN_S = 0.0003
SPIN_SHARE_MAX = 0.1      #: the spin is at most this share of the (wall-clock) period


class Clock(Protocol):
    """The clocks and sleep a :class:`Deadline` runs on (the :mod:`time` module is one)."""

    def monotonic(self) -> float: ...

    def time(self) -> float: ...

    def sleep(self, secs: float, /) -> None: ...


def sleep_until(clock: Clock, t: float, spin_s: float = 0.0) -> None:
    """Sleep to ``t`` [s of ``clock.monotonic()``], spinning its last ``spin_s`` [s] (none when late)."""
    wait = t - clock.monotonic()
    if wait > spin_s:
        clock.sleep(wait - spin_s)
    while clock.monotonic() < t:
        pass


class Deadline:
    """Absolute deadlines every ``period_s``, phased ``phase_s`` after the sensor stream.

    Parameters
    ----------
    period_s : float
        The loop period, s of wall time.
    phase_s : float
        How long after its sensor set is due a cycle's command is sent, s.
    spin_s : float
        The last this long before each send is spun, s; at most :data:`SPIN_SHARE_MAX` of the period.
    start_s : float or None
        When the stream's first set was received, s of ``clock.monotonic()`` (None: now). The first
        deadline is ``phase_s`` after it, a whole number of periods on if that has passed already.
    clock : Clock, optional
        The :mod:`time` module, or a stand-in for it.

    Attributes
    ----------
    next_s : float
        The next deadline, s of ``clock.monotonic()``.
    overruns : int
        Periods skipped because a cycle ended past the next deadline.
    lead_s : float
        How long before the deadline the core steps, s: :data:`COMPUTE_LEAD_S`, at most ``phase_s``.
    """

    def __init__(self, period_s: float, phase_s: float, spin_s: float = SPIN_S, start_s: float | None = None,
                 clock: Clock = time) -> None:
        self.period_s, self.phase_s, self.clock = period_s, phase_s, clock
        self.lead_s = min(COMPUTE_LEAD_S, phase_s)
        self.spin_s = min(spin_s, SPIN_SHARE_MAX * period_s)   # a fast --speed: not a spin through the period
        now = clock.monotonic()
        self.next_s = (now if start_s is None else start_s) + phase_s
        while self.next_s <= now:          # the first set may have waited in the queue: keep its phase
            self.next_s += period_s
        self.overruns = 0
        self._ready_s = now
        self._sent_s: float | None = None

    def sleep_to_step(self) -> None:
        """Sleep until ``lead_s`` before the deadline: the time to step the core."""
        sleep_until(self.clock, self.next_s - self.lead_s)

    def ready(self) -> None:
        """Mark the start of the step (the reference for :meth:`lock` and :meth:`compute_s`)."""
        self._ready_s = self.clock.monotonic()

    def compute_s(self) -> float:
        """Time since :meth:`ready`, s."""
        return self.clock.monotonic() - self._ready_s

    def lock(self, received_s: float) -> None:
        """Pull the deadlines towards the phase of the set due this period.

        Parameters
        ----------
        received_s : float
            The set's receive time, s of ``clock.time()`` (the bus clock), taken at :meth:`ready`.
        """
        err = received_s - (self.clock.time() - self._ready_s) - (self.next_s - self.phase_s)
        self.next_s += PHASE_GAIN * min(max(err, -PHASE_CLIP_S), PHASE_CLIP_S)

    def sleep_to_send(self) -> float:
        """Sleep (and spin) to the deadline; return the time since the previous send, s (0 at the first)."""
        sleep_until(self.clock, self.next_s, self.spin_s)
        now = self.clock.monotonic()
        since = 0.0 if self._sent_s is None else now - self._sent_s
        self._sent_s = now
        return since

    def advance(self) -> int:
        """Move to the next period's deadline, past every one already missed.

        Returns
        -------
        int
            Periods skipped (0 normally), also added to :attr:`overruns`.
        """
        self.next_s += self.period_s
        late = self.clock.monotonic() - self.next_s
        if late <= 0:
            return 0
        missed = int(late // self.period_s) + 1
        self.overruns += missed
        self.next_s += missed * self.period_s
        return missed
