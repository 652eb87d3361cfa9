"""The safety state machine: STANDBY (motors off), BALANCING, FAULT.

FAULT is entered on pitch beyond the limit, on sensor frames missing for
``sensor_timeout_periods`` control periods, on bus-off and on a motor-driver
fault. It cuts torque and is left only by an explicit re-arm, which is refused
while the cause persists. Pure: the caller passes the events.
"""
from __future__ import annotations

from enum import IntEnum

import numba
import numpy as np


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


# plain ints: enum attribute access costs microseconds per use on the control path
_STANDBY, _BALANCING, _FAULT = int(Mode.STANDBY), int(Mode.BALANCING), int(Mode.FAULT)
_PITCH, _TIMEOUT = int(FaultCause.PITCH_LIMIT), int(FaultCause.SENSOR_TIMEOUT)
_BUS_OFF, _DRIVER = int(FaultCause.BUS_OFF), int(FaultCause.DRIVER_FAULT)


@numba.njit(cache=True)
def safety_car(mode: int, cause: int, missed: int, pitch_rad: float, sensors_valid: bool, bus_off: bool,
               driver_fault: bool, arm: bool, disarm: bool, fault_pitch_rad: float, timeout_periods: int
               ) -> tuple[int, int, int]:
    """One car's mode transition for one period (compiled). Returns (mode, cause, missed)."""
    missed = 0 if sensors_valid else missed + 1
    now = 0
    if abs(pitch_rad) > fault_pitch_rad:
        now |= _PITCH
    if missed >= timeout_periods:
        now |= _TIMEOUT
    if bus_off:
        now |= _BUS_OFF
    if driver_fault:
        now |= _DRIVER
    if mode == _BALANCING:
        if now != 0:
            return _FAULT, now, missed
        if disarm:
            return _STANDBY, cause, missed
        return mode, cause, missed
    if arm and now == 0:
        return _BALANCING, 0, missed
    return mode, cause, missed


@numba.njit(cache=True)
def _safety_loop(mode, cause, missed, pitch, valid, bus_off, drv, arm, disarm, limit, timeout):
    n = mode.shape[0]
    m2, c2, k2 = np.empty(n, np.int64), np.empty(n, np.int64), np.empty(n, np.int64)
    for i in range(n):
        m2[i], c2[i], k2[i] = safety_car(mode[i], cause[i], missed[i], pitch[i], valid[i], bus_off[i], drv[i], arm[i],
                                         disarm[i], limit, timeout)
    return m2, c2, k2


def safety_step(mode: np.ndarray, cause: np.ndarray, missed: np.ndarray, *, pitch_rad: np.ndarray,
                sensors_valid: np.ndarray, bus_off: np.ndarray, driver_fault: np.ndarray, arm: np.ndarray,
                disarm: np.ndarray, fault_pitch_rad: float, timeout_periods: int
                ) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    """Advance the mode of N cars by one control period (see :func:`safety_car`).

    Parameters
    ----------
    mode, cause : ndarray
        int (N,): current :class:`Mode` and :class:`FaultCause` flags.
    missed : ndarray
        int (N,): consecutive control periods without a valid sensor set.
    pitch_rad : ndarray
        Estimated pitch (N,) [rad].
    sensors_valid, bus_off, driver_fault, arm, disarm : ndarray
        bool (N,) events of this period. ``arm`` asks STANDBY or FAULT to go to BALANCING.
    fault_pitch_rad : float
        Pitch limit [rad].
    timeout_periods : int
        Missing periods that make a sensor timeout.

    Returns
    -------
    (ndarray, ndarray, ndarray)
        New mode, cause and missed-period count.
    """
    i64 = lambda a: np.ascontiguousarray(a, np.int64)  # noqa: E731
    b = lambda a: np.ascontiguousarray(a, np.bool_)  # noqa: E731
    return _safety_loop(i64(mode), i64(cause), i64(missed), np.ascontiguousarray(pitch_rad, np.float64),
                        b(sensors_valid), b(bus_off), b(driver_fault), b(arm), b(disarm), float(fault_pitch_rad),
                        int(timeout_periods))
