"""The firmware's two schedulers over :class:`firmware_py.shell.CarShell`, and its start-up.

- **timer** (:func:`run_timer`): absolute deadlines at the control period, phase-locked on the
  sensor stream (:class:`firmware_py.deadline.Deadline`, :class:`firmware_py.sensor_stream.SensorStream`).
- **lockstep** (:func:`run_lockstep`): one step per sensor set from the plant, which paces the run.
"""
from __future__ import annotations

import time
from typing import Protocol, cast

from base.errors import LockstepTimeout
from firmware_py.deadline import SPIN_S, Clock, Deadline
from firmware_py.link_port import BeaconPort, LockstepLink
from firmware_py.sensor_stream import SensorStream
from firmware_py.shell import CarShell
from hal.bus import PreparedFrame
from hal.car_io import SensorSet, SensorSource
from hal.frames import FirmwareState

SENSOR_PHASE_S = 0.001   #: timer mode: a cycle's command is sent this long after its sensor set is due (default)


class TimedShell(Protocol):
    """What :func:`run_timer` drives (:class:`CarShell` is one)."""

    k: int                 #: steps taken (the loop adds the skipped ones)
    overruns: int          #: periods skipped
    compute_s: float       #: the last step's compute time, s
    loop_period_s: float   #: time between the last two sends, s

    @property
    def io(self) -> SensorSource: ...

    @property
    def dt(self) -> float: ...

    def step(self, sensors: SensorSet | None, sensor_age_s: float = 0.0) -> PreparedFrame: ...

    def act(self, cmd: PreparedFrame) -> None: ...


def run_timer(shell: TimedShell, steps: int, speed: float, stop: list[bool], first: SensorSet | None = None,
              first_rx_s: float | None = None, end_step: int | None = None, end_after_missing: int = 2,
              phase_s: float = SENSOR_PHASE_S, spin_s: float = SPIN_S, clock: Clock = time) -> bool:
    """Fixed-rate loop on absolute deadlines; overruns are counted and missed cycles skipped.

    The deadlines are phased ``phase_s`` (scenario time) after the sensor stream (``first_rx_s``, the
    first set's arrival, s of ``clock.monotonic()``), so each cycle reads a set sampled just before it
    and its command reaches the driver before the next period: the one-sample delay the controller is
    designed for. The core steps ``lead_s`` before the deadline on the set in by then, or as the
    period's set comes in when it is later; the command is sent at the deadline, so its timing on the
    bus is the loop's wake-up alone, not a decode, a step and an encode, each slow just after a wake-up
    (docs/sitl.md). Each due set's arrival pulls the deadlines towards its phase, so a
    sensor clock that drifts from ours never slips a period. The core is told how many periods older
    than due its set is, and a cycle after skipped ones steps the time they took.

    From ``end_step`` on (the scenario's duration; the steps after it are the grace period in which the
    plant, which ends the run, finishes), ``end_after_missing`` periods in a row without sensors end
    the loop: the plant has stopped. The caller passes one period fewer than the sensor timeout, so a
    normal end is not reported as a FAULT. Returns True when the loop ended that way.
    """
    deadline = Deadline(shell.dt / speed, phase_s / speed, spin_s, first_rx_s, clock)
    stream = SensorStream(shell.io, first, clock)
    while shell.k < steps and not stop[0]:
        if stream.first is None:                  # else the start-up's set is in hand: step on it at once
            deadline.sleep_to_step()
        sensors = stream.due(deadline.next_s)
        if end_step is not None and shell.k >= end_step and stream.missing >= end_after_missing:
            return True
        deadline.ready()
        if sensors is not None and stream.lag == 0:   # this period's set: keep the deadlines phased on it
            deadline.lock(sensors.timestamp_s)
        cmd = shell.step(sensors, stream.lag * shell.dt)
        shell.compute_s = deadline.compute_s()
        shell.loop_period_s = deadline.sleep_to_send()
        shell.act(cmd)
        skipped = deadline.advance()              # an overrun: skip the missed cycles, don't burst
        shell.overruns += skipped
        shell.k += skipped                        # the skipped cycles' time still passes
        stream.skipped(skipped)
    return False


def run_lockstep(shell: CarShell, steps: int, timeout_s: float, stop: list[bool],
                 first: SensorSet | None = None) -> None:
    """One step per sensor set; the plant paces the run.

    Raises
    ------
    LockstepTimeout
        No sensor set before the first step within ``timeout_s``.
    """
    while shell.k < steps and not stop[0]:
        sensors, first = (first, None) if first is not None else (shell.io.read_sensors(timeout_s), None)
        if sensors is None:
            if shell.k == 0:
                raise LockstepTimeout(f"{shell.robot_id}: no sensor frames from the plant within {timeout_s:g} s")
            return  # the plant finished (or died): the launcher decides which
        start = time.monotonic()
        shell.cycle(sensors)
        shell.compute_s = time.monotonic() - start


def start_up(shell: CarShell, link: BeaconPort | None, timeout_s: float, wait_peers: set[str],
             stop: list[bool]) -> SensorSet | None:
    """Wait until the cars that hear this one (and ``wait_peers``) are present, then say "ready" until
    the plant's first sensor set arrives; publish beacon seq 0 and return that sensor set.

    A car's liveliness token is declared after its subscriptions, so once its token is seen here,
    this session knows its subscriptions and beacon seq 0 will reach it.

    Raises
    ------
    LockstepTimeout
        When the peers or the plant do not show up within ``timeout_s``.
    """
    end = time.monotonic() + timeout_s
    need = (shell.listeners() | wait_peers) if link is not None else set()
    while link is not None and need - link.alive_peers():
        if time.monotonic() > end or stop[0]:
            raise LockstepTimeout(f"{shell.robot_id}: peers {sorted(need - link.alive_peers())} not present within "
                                  f"{timeout_s:g} s")
        time.sleep(0.02)
    while not stop[0]:
        shell.io.send_heartbeat(FirmwareState.STANDBY)  # "ready": the plant starts when every car said so
        sensors = shell.io.read_sensors(0.1)
        if sensors is not None:
            shell.initial_beacon()
            if link is not None and shell.hears_ref and shell.lockstep:
                cast(LockstepLink, link).wait_reference(shell.timeout_s)
            return sensors
        if time.monotonic() > end:
            raise LockstepTimeout(f"{shell.robot_id}: no sensor frames from the plant within {timeout_s:g} s")
    return None
