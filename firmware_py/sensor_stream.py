"""The timer loop's sensor sets: the newest one, waited for until it is the period's own, and its lag.

A cycle steps on the newest set in. The IMU frames' rolling counters say how many sample periods
came since the previous set (:attr:`hal.car_io.SensorSet.periods`), so the stream knows how many
periods older than due the set in use is (its *lag*): the core is told, and a stale or early set is
not read as a speed change. A lag that stays (16 frames lost in a row look like none to a 4-bit
counter) is reset after :data:`LAG_RESYNC_CYCLES` cycles.
"""
from __future__ import annotations

import time

from firmware_py.deadline import Clock
from hal.car_io import SensorSet, SensorSource

#: Longest time one step integrates, in control periods (100 ms at 200 Hz): twice the driver's 50 ms
#: watchdog, which has cut the torque (and so faulted the car) long before. A shorter bound would step
#: less time than the wheels' travel in the newest sensor set: a speed error the size of the stall.
MAX_STEP_PERIODS = 20
#: A sensor lag that is not 0 for this many cycles in a row is reset to 0. A late set is a one- or
#: two-cycle event; a lag that stays says the count went wrong, and the stream is taken as it now is.
LAG_RESYNC_CYCLES = 8


def latest_sensors(io: SensorSource) -> SensorSet | None:
    """The newest complete sensor set already queued (older ones are dropped); its ``periods`` adds
    those of the dropped sets, so it counts the sample periods since the set the caller used last."""
    last, periods = None, 0
    while True:
        s = io.read_sensors(0.0)
        if s is None:
            if last is not None:
                last.periods = periods
            return last
        last, periods = s, periods + s.periods


def newest_of(early: SensorSet | None, later: SensorSet | None) -> SensorSet | None:
    """The newer of two consecutive reads' sets, its ``periods`` counting both (``later`` came after
    ``early``; either may be None)."""
    if early is None:
        return later
    if later is None:
        return early
    later.periods += early.periods
    return later


def sensor_lag(lag: int, cycles: int, sensors: SensorSet | None) -> int:
    """How many periods older than its cycle's due set the set in use is, after one more cycle.

    Parameters
    ----------
    lag : int
        The lag at the previous cycle, periods.
    cycles : int
        Periods since the previous cycle (1, or more after skipped cycles).
    sensors : SensorSet or None
        This cycle's set (``periods`` samples after the previous one), or None when none arrived.

    Returns
    -------
    int
        ``lag + cycles - periods``, clipped to -2..MAX_STEP_PERIODS. 0 normally; 1 when this period's
        set is late and the previous one is used again (or is still the newest); -1 when a cycle that
        started late read the next period's set.
    """
    lag += cycles - (0 if sensors is None else sensors.periods)
    return min(max(lag, -2), MAX_STEP_PERIODS)


class SensorStream:
    """One car's sensor sets, a cycle at a time, with their lag.

    Parameters
    ----------
    io : SensorSource
    first : SensorSet or None
        The start-up's set: the first cycle's, taken as due (it sets the phase).
    clock : Clock, optional
        The :mod:`time` module, or a stand-in for it.

    Attributes
    ----------
    lag : int
        Periods the newest set is older than due, at the last :meth:`due` (0 normally).
    missing : int
        Cycles in a row without a set.
    """

    def __init__(self, io: SensorSource, first: SensorSet | None = None, clock: Clock = time) -> None:
        self.io, self.clock = io, clock
        self.first = first
        self.lag = 0
        self.missing = 0
        self._cycles = 1       # periods since the previous cycle
        self._lagging = 0      # cycles in a row with a lag

    def due(self, deadline_s: float) -> SensorSet | None:
        """This cycle's set: the newest, as soon as it is this period's, else whatever came by ``deadline_s``.

        Parameters
        ----------
        deadline_s : float
            The cycle's deadline, s of ``clock.monotonic()``.

        Returns
        -------
        SensorSet or None
            None when none arrived since the previous cycle. :attr:`lag` and :attr:`missing` follow it.
        """
        first, self.first = self.first, None
        if first is not None:
            sensors, self.lag = newest_of(first, latest_sensors(self.io)), 0
        else:
            sensors = self.wait_for_due(deadline_s)
            self.lag = sensor_lag(self.lag, self._cycles, sensors)
        self._lagging = self._lagging + 1 if self.lag else 0
        if self._lagging >= LAG_RESYNC_CYCLES:
            self.lag = self._lagging = 0
        self._cycles = 1
        self.missing = 0 if sensors is not None else self.missing + 1
        return sensors

    def wait_for_due(self, deadline_s: float) -> SensorSet | None:
        """The newest set, waited for until it is this period's or ``deadline_s`` passes.

        A set already queued but older than due (one that came late, after its own cycle) does not
        end the wait: the due one may still come before the deadline.
        """
        sensors = latest_sensors(self.io)
        while sensor_lag(self.lag, self._cycles, sensors) > 0:
            wait = deadline_s - self.clock.monotonic()
            got = self.io.read_sensors(wait) if wait > 0 else None
            if got is None:
                break
            sensors = newest_of(sensors, newest_of(got, latest_sensors(self.io)))
        return sensors

    def skipped(self, cycles: int) -> None:
        """Count ``cycles`` periods the loop skipped since the last :meth:`due`."""
        self._cycles += cycles
