"""The safety state machine: STANDBY (motors off), BALANCING, FAULT, and the remote's HOLD and KILLED.

FAULT is entered on pitch beyond the limit, on sensor frames missing for
``sensor_timeout_periods`` control periods, on bus-off and on a motor-driver
fault. It cuts torque and is left only by an explicit re-arm, which is refused
while the cause persists. Pure: the caller passes the events. The compiled code
names modes and causes by these enums (numba folds them to constants).

The remote's commands (:class:`comms.messages.CommandKind`, checked by the shell) arrive as inputs:
``stop`` takes a balancing car to HOLD (it keeps balancing while its desired speed ramps to zero
through the shaper, then holds its place; it leaves the formation consensus); ``kill`` takes any car
to KILLED (torque zero at once, latched until an ``arm``); ``arm`` leaves STANDBY, FAULT, KILLED or
HOLD for BALANCING when no fault is present (the shell's pre-arm checks come first).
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
    HOLD = 3
    KILLED = 4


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
        This period's events: ``sensors_valid``, ``bus_off``, ``driver_fault``, ``arm`` (STANDBY, FAULT,
        KILLED or HOLD to BALANCING), ``disarm``, ``stop`` (BALANCING to HOLD), ``kill`` (any to KILLED).
    """
    s.missed = 0 if m.sensors_valid else s.missed + 1
    now = faults_now(p, s, m)
    if m.kill:
        s.mode = Mode.KILLED
    elif s.mode == Mode.BALANCING or s.mode == Mode.HOLD:
        if now != 0:
            s.mode, s.cause = Mode.FAULT, now
        elif m.disarm:
            s.mode = Mode.STANDBY
        elif m.stop:
            s.mode = Mode.HOLD
        elif m.arm:
            s.mode = Mode.BALANCING
    elif m.arm and now == 0:
        s.mode, s.cause = Mode.BALANCING, FaultCause.NONE


@numba.njit(cache=True)
def is_driving(mode: int) -> bool:
    """The motors are on: BALANCING or HOLD (compiled)."""
    return mode == Mode.BALANCING or mode == Mode.HOLD


@numba.njit(cache=True)
def hold_car(p: Any, s: Any) -> None:
    """HOLD's desired signal, set once as the car enters HOLD (compiled): zero speed at the point where
    the shaper, braking from the car's speed at its own limit, comes to rest. The shaper then ramps the
    desired speed to zero (jerk- and acceleration-limited) and holds that point."""
    a_brake = 0.5 * min(p.a_max_m_s2, p.j_max_m_s3 / p.shaper_wn_rad_s)
    v = s.v_m_s
    s.obs_x_m, s.obs_v_m_s = s.x_m + v * abs(v) / (2.0 * a_brake), 0.0
    s.shp_x_m, s.shp_v_m_s = s.x_m, v
