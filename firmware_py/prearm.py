"""The pre-arm checks: an ARM from the remote is accepted only when each one passes (pure; PX4's pre-arm).

The checks, in order (the first that fails is the refusal's reason, sent back to the remote and logged):

=====================  ==============================================================================
reason                 fails when
=====================  ==============================================================================
``not_upright``        ``|pitch|`` above ``limits.arm_pitch_rad``
``not_still``          ``|pitch rate|`` above ``limits.arm_rate_rad_s`` or ``|speed|`` above ``arm_speed_m_s``
``not_calibrated``     the car file requires a calibration and holds none
``sensors_stale``      no sensor set, or the last older than ``limits.arm_sensor_age_s``
``neighbours_missing`` a neighbour this car hears sent no fresh beacon (any mode counts: it is present)
``fault``              a fault is present (bus-off, driver fault, sensor timeout): the core would refuse
=====================  ==============================================================================
"""
from __future__ import annotations

from dataclasses import dataclass
from typing import Any, Iterable

from base.config import Limits

REASONS = ("not_upright", "not_still", "not_calibrated", "sensors_stale", "neighbours_missing", "fault")


@dataclass(frozen=True)
class ArmState:
    """What the checks read of one car at one cycle.

    Parameters
    ----------
    pitch_rad, pitch_rate_rad_s : float
        Estimated pitch [rad] and the gyro's pitch rate [rad/s].
    v_m_s : float
        Estimated wheel speed [m/s].
    calibrated : bool
        The car's calibration is present, or its car file requires none.
    sensor_age_s : float or None
        Age of the last sensor set [s] (None: none yet).
    missing : iterable of str
        Neighbours without a fresh beacon.
    fault : bool
        A fault is present now (bus-off, driver fault, sensors timed out).
    """

    pitch_rad: float
    pitch_rate_rad_s: float
    v_m_s: float
    calibrated: bool
    sensor_age_s: float | None
    missing: Iterable[str] = ()
    fault: bool = False


def refusal(lm: Limits, st: ArmState) -> str | None:
    """The first failed check's reason (:data:`REASONS`), or None when ARM may go ahead."""
    if abs(st.pitch_rad) > lm.arm_pitch_rad:
        return "not_upright"
    if abs(st.pitch_rate_rad_s) > lm.arm_rate_rad_s or abs(st.v_m_s) > lm.arm_speed_m_s:
        return "not_still"
    if not st.calibrated:
        return "not_calibrated"
    if st.sensor_age_s is None or st.sensor_age_s > lm.arm_sensor_age_s:
        return "sensors_stale"
    if list(st.missing):
        return "neighbours_missing"
    if st.fault:
        return "fault"
    return None


def calibrated(car: Any) -> bool:
    """The car's calibration check: passes unless its car file requires a calibration it does not hold.

    Reads ``calibration_required`` (bool) and ``calibration`` (None when absent) where the car model has them.
    """
    if not getattr(car, "calibration_required", False):
        return True
    return getattr(car, "calibration", None) is not None
