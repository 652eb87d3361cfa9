"""``dualbeacon car calibrate-imu``: the pitch gyro's bias and the IMU's mounting pitch, the car held
still and upright on a stand (PX4's ``commander calibrate gyro`` and level calibration, in one).

The car's pitch is zero when it is upright, so what the accelerometer reads then is the IMU's
mounting pitch, and what the gyro reads is its bias. Both are averaged over the hold; the routine
refuses when the car is not still (the wheels turn, the gyro or the tilt vary more than a still car
allows) or not upright, or when gravity's magnitude is off by more than 2 %.
"""
from __future__ import annotations

import datetime
import math
from dataclasses import dataclass

import numpy as np

from tools.car.link import Refused, Samples

#: A still car's gyro standard deviation is its noise (MPU-6050: ~0.002 rad/s); this allows a busy bench.
GYRO_STD_MAX_RAD_S = 0.01
#: ... and its tilt's (the accelerometer's noise through atan2: ~0.004 rad).
TILT_STD_MAX_RAD = 0.01
#: The mounting pitch a car held upright can have; more means it is not upright.
OFFSET_MAX_RAD = 0.2
#: Encoder counts either wheel may change by while held still (a quantisation flicker).
ENCODER_STILL_COUNTS = 2
GRAVITY_TOLERANCE = 0.02


@dataclass(frozen=True)
class ImuCalibration:
    """The result: what :mod:`base.fleet` stores under ``calibration.imu``.

    Attributes
    ----------
    gyro_bias_rad_s : float
    pitch_offset_rad : float
    gyro_std_rad_s, tilt_std_rad : float
        The spreads over the hold.
    gravity_m_s2 : float
        The mean specific force's magnitude.
    samples : int
    """

    gyro_bias_rad_s: float
    pitch_offset_rad: float
    gyro_std_rad_s: float
    tilt_std_rad: float
    gravity_m_s2: float
    samples: int

    def as_section(self) -> dict[str, object]:
        return {"gyro_bias_rad_s": round(self.gyro_bias_rad_s, 7), "pitch_offset_rad": round(self.pitch_offset_rad, 6),
                "gyro_std_rad_s": round(self.gyro_std_rad_s, 6), "samples": self.samples,
                "date": datetime.datetime.now(datetime.timezone.utc).isoformat(timespec="seconds")}


def fit_imu(s: Samples, gravity_m_s2: float) -> ImuCalibration:
    """The gyro bias and the mounting pitch from a still hold.

    Parameters
    ----------
    s : Samples
        The hold's sensor sets (at least 100).
    gravity_m_s2 : float
        The car file's gravity [m/s^2].

    Raises
    ------
    Refused
        Saying why: too few samples, the wheels turned, the car moved, it is not upright, or |g| is off.
    """
    if len(s) < 100:
        raise Refused(f"only {len(s)} sensor sets in the hold (at least 100 needed): is the IMU node sending?")
    tilt = np.arctan2(-s.accel_x_m_s2, s.accel_z_m_s2)
    g_std, t_std = float(np.std(s.gyro_pitch_rad_s)), float(np.std(tilt))
    if g_std > GYRO_STD_MAX_RAD_S:
        raise Refused(f"the car moves: the pitch gyro varies by {g_std:.4f} rad/s (at most {GYRO_STD_MAX_RAD_S} "
                      "for a still car); hold it still on a stand")
    if t_std > TILT_STD_MAX_RAD:
        raise Refused(f"the car moves: its tilt varies by {t_std:.4f} rad (at most {TILT_STD_MAX_RAD}); "
                      "hold it still on a stand")
    moved = np.abs(s.enc - s.enc[0]).max(axis=0)
    if moved.max() > ENCODER_STILL_COUNTS:
        raise Refused(f"the wheels turned during the hold (left {moved[0]}, right {moved[1]} counts): "
                      "hold the car still, wheels too")
    g = float(np.mean(np.hypot(s.accel_x_m_s2, s.accel_z_m_s2)))
    if abs(g / gravity_m_s2 - 1.0) > GRAVITY_TOLERANCE:
        raise Refused(f"the accelerometer reads |g| = {g:.3f} m/s^2, not {gravity_m_s2:g} within 2 %: "
                      "its scale or axes are wrong (the IMU node's configuration)")
    offset = float(math.atan2(-np.mean(s.accel_x_m_s2), np.mean(s.accel_z_m_s2)))
    if abs(offset) > OFFSET_MAX_RAD:
        raise Refused(f"the car is not upright: it reads a pitch of {offset:.3f} rad (at most {OFFSET_MAX_RAD} "
                      "for a mounting offset); stand it upright, or check the IMU's mounting")
    return ImuCalibration(float(np.mean(s.gyro_pitch_rad_s)), offset, g_std, t_std, g, len(s))
