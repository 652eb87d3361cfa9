"""The safety state machine: STANDBY (motors off), BALANCING, FAULT.

FAULT is entered on pitch beyond the limit, on sensor frames missing for
``sensor_timeout_periods`` control periods, on bus-off and on a motor-driver
fault. It cuts torque and is left only by an explicit re-arm, which is refused
while the cause persists. Pure: the caller passes the events. The compiled code
names modes and causes by these enums (numba folds them to constants).
"""
from __future__ import annotations

from enum import IntEnum
from typing import Any

import numba


class Mode(IntEnum):
    """Safety mode of one car (the value travels in beacons and telemetry)."""

    STANDBY = 0
    BALANCING = 1
    FAULT = 2


class FaultCause(IntEnum):
    """Bit flags recorded with a FAULT."""

    NONE = 0
    PITCH_LIMIT = 1
    SENSOR_TIMEOUT = 2
    BUS_OFF = 4
    DRIVER_FAULT = 8


def describe_causes(cause: int) -> str:
    """The set :class:`FaultCause` flags of ``cause``, e.g. ``"pitch_limit+sensor_timeout"`` (``"none"`` for 0)."""
    names = [c.name.lower() for c in FaultCause if c and int(cause) & c]
    return "+".join(names) or "none"


@numba.njit(cache=True)
def faults_now(p: Any, s: Any, m: Any) -> int:
    """The :class:`FaultCause` flags present this period (compiled). ``s.missed`` is already counted."""
    now = 0
    if abs(s.pitch_rad) > p.fault_pitch_rad:
        now |= FaultCause.PITCH_LIMIT
    if s.missed >= p.sensor_timeout_periods:
        now |= FaultCause.SENSOR_TIMEOUT
    if m.bus_off:
        now |= FaultCause.BUS_OFF
    if m.driver_fault:
        now |= FaultCause.DRIVER_FAULT
    return now


@numba.njit(cache=True)
def safety_car(p: Any, s: Any, m: Any) -> None:
    """One car's mode transition for one period, in place on its state record (compiled; the core's step 2).

    Parameters
    ----------
    p : records.CONFIG record
        ``fault_pitch_rad`` [rad] and ``sensor_timeout_periods``.
    s : records.STATE record
        ``mode``, ``cause`` and ``missed`` (consecutive periods without a valid sensor set) are
        updated; ``pitch_rad`` is this period's estimate [rad].
    m : records.INPUT record
        This period's events: ``sensors_valid``, ``bus_off``, ``driver_fault``, ``arm`` (STANDBY or
        FAULT to BALANCING), ``disarm``.
    """
    s.missed = 0 if m.sensors_valid else s.missed + 1
    now = faults_now(p, s, m)
    if s.mode == Mode.BALANCING:
        if now != 0:
            s.mode, s.cause = Mode.FAULT, now
        elif m.disarm:
            s.mode = Mode.STANDBY
    elif m.arm and now == 0:
        s.mode, s.cause = Mode.BALANCING, FaultCause.NONE
