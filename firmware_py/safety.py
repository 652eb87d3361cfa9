"""The safety state machine: STANDBY (motors off), BALANCING, FAULT.

FAULT is entered on pitch beyond the limit, on sensor frames missing for
``sensor_timeout_periods`` control periods, on bus-off and on a motor-driver
fault. It cuts torque and is left only by an explicit re-arm, which is refused
while the cause persists. Pure: the caller passes the events.
"""
from __future__ import annotations

from enum import IntEnum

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


# plain ints: enum attribute access costs microseconds per use on the control path
_STANDBY, _BALANCING, _FAULT = int(Mode.STANDBY), int(Mode.BALANCING), int(Mode.FAULT)
_PITCH, _TIMEOUT = int(FaultCause.PITCH_LIMIT), int(FaultCause.SENSOR_TIMEOUT)
_BUS_OFF, _DRIVER = int(FaultCause.BUS_OFF), int(FaultCause.DRIVER_FAULT)


def safety_step(mode: np.ndarray, cause: np.ndarray, missed: np.ndarray, *, pitch_rad: np.ndarray,
                sensors_valid: np.ndarray, bus_off: np.ndarray, driver_fault: np.ndarray, arm: np.ndarray,
                disarm: np.ndarray, fault_pitch_rad: float, timeout_periods: int
                ) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    """Advance the mode of N cars by one control period.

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
    missed = np.where(sensors_valid, 0, missed + 1)
    now = ((np.abs(pitch_rad) > fault_pitch_rad) * _PITCH | (missed >= timeout_periods) * _TIMEOUT
           | bus_off * _BUS_OFF | driver_fault * _DRIVER)
    balancing = mode == _BALANCING
    trip = balancing & (now != 0)
    can_arm = arm & (now == 0) & ~balancing
    off = disarm & balancing
    new_mode = np.where(trip, _FAULT, np.where(can_arm, _BALANCING, np.where(off, _STANDBY, mode)))
    new_cause = np.where(trip, now, np.where(can_arm, 0, cause))
    return new_mode, new_cause, missed
