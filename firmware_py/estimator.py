"""State estimation from raw sensors, one car at a time (the core's step 1).

- Pitch: a two-state Kalman filter (angle, gyro bias) on the pitch gyro, corrected by
  the accelerometer's gravity direction. The accelerometer also feels the car's own
  acceleration; the wheels' acceleration (from the encoders, low-passed) is removed
  from it first. (Removing the *model's* prediction a1 psi + b1 u instead feeds the
  pitch estimate back into its own correction and settles on a wrong pitch.)
- Position and speed: the two wheel encoders measure wheel rotation relative to the
  body, so x = r (phi_rel + psi); an alpha-beta filter, predicting with the filtered
  acceleration, gives position and speed without the lag of a plain difference.
- Heading: the yaw gyro integrated, pulled slowly to the encoders' differential odometry.

Encoder counts arrive as wrapping 24-bit integers; they are unwrapped with modular deltas.
"""
from __future__ import annotations

from dataclasses import dataclass
from typing import Any

import numba
import numpy as np

ENCODER_MODULUS = 1 << 24


@dataclass(frozen=True)
class EstimatorParams:
    """Tuning and geometry.

    Attributes
    ----------
    wheel_radius_m, track_width_m : float
    counts_per_rev : int
    q_angle, q_bias, r_angle : float
        Kalman filter process noise densities [rad^2/s, rad^2/s^3] and accelerometer angle variance [rad^2].
        The accelerometer also feels the car's own acceleration, so it is trusted only slowly:
        these values settle to a gain of about 0.007 per 5 ms step (a 0.7 s time constant).
    gyro_bias_rad_s, pitch_offset_rad : float
        Calibration: the pitch gyro's bias at rest [rad/s] and the IMU's mounting pitch [rad], both
        subtracted from the readings (``dualbeacon car calibrate-imu``). Zero by default.
    wheel_radius_left_m, wheel_radius_right_m : float or None
        Calibration: each wheel's rolling radius [m] (``dualbeacon car calibrate-odometry``); None
        takes ``wheel_radius_m``.
    alpha, beta : float
        Alpha-beta filter gains for position and speed.
    yaw_blend : float
        Per-step pull of the gyro heading to the encoders' heading.
    accel_blend : float
        Per-step low-pass gain of the wheel acceleration estimate.
    """

    wheel_radius_m: float
    track_width_m: float
    counts_per_rev: int
    q_angle: float = 1e-3
    q_bias: float = 1e-5
    r_angle: float = 1e-1
    alpha: float = 0.35
    beta: float = 0.06
    yaw_blend: float = 0.01
    accel_blend: float = 0.1
    gyro_bias_rad_s: float = 0.0
    pitch_offset_rad: float = 0.0
    wheel_radius_left_m: float | None = None
    wheel_radius_right_m: float | None = None


def write_params(p: Any, e: EstimatorParams) -> None:
    """Set a :data:`records.CONFIG` record's estimator fields."""
    p["wheel_radius_m"], p["track_width_m"], p["rad_per_count"] = (e.wheel_radius_m, e.track_width_m,
                                                                   2.0 * np.pi / e.counts_per_rev)
    p["q_angle"], p["q_bias"], p["r_angle"] = e.q_angle, e.q_bias, e.r_angle
    p["alpha"], p["beta"], p["yaw_blend"], p["accel_blend"] = e.alpha, e.beta, e.yaw_blend, e.accel_blend
    p["cal_gyro_bias_rad_s"], p["cal_pitch_offset_rad"] = e.gyro_bias_rad_s, e.pitch_offset_rad
    p["wheel_radius_left_m"] = e.wheel_radius_m if e.wheel_radius_left_m is None else e.wheel_radius_left_m
    p["wheel_radius_right_m"] = e.wheel_radius_m if e.wheel_radius_right_m is None else e.wheel_radius_right_m


@numba.njit(cache=True)
def estimate_car(p: Any, s: Any, m: Any, enc: np.ndarray) -> None:
    """One car's estimation step, in place on its state record (compiled; the core's step 1).

    Parameters
    ----------
    p : records.CONFIG record
        Geometry and tuning (``wheel_radius_m`` [m], ``rad_per_count`` [rad], ``q_angle`` ...) and the
        step ``dt_s`` [s].
    s : records.STATE record
        The car's state; its estimator fields are updated.
    m : records.INPUT record
        This period's IMU [rad/s, m/s^2], ``sensors_valid`` and ``sensor_age_s`` [s].
    enc : ndarray
        (2,) int64 raw (wrapping) encoder counts, left and right.

    Notes
    -----
    ``m.sensor_age_s`` is how long before this step's time the sensors were sampled (0 in lockstep and
    ``sim``; in real time a set can be a period old, or a period new when a late cycle reads the next
    one). The encoders' position is carried forward by it at the predicted speed before it corrects
    the prediction, so a stale or early set does not read as a speed change. It is clipped to
    +-2 ``dt_s``: the carry-forward feeds the estimate's own speed back into its correction, and from
    about 3 ``dt_s`` on that loop grows faster than the filter damps it.

    The first valid reading after start (``enc_seen`` False) is the encoders' zero, not travel, and
    starts the pitch estimate at the accelerometer's tilt (so a car lying down is seen as such and
    the safety state machine refuses to arm it). Invalid sensors only predict.
    """
    valid, dt = m.sensors_valid, p.dt_s
    # calibration: the gyro's bias and the IMU's mounting pitch come off the readings (x - 0.0 is x)
    gyro = m.gyro_pitch_rad_s - p.cal_gyro_bias_rad_s
    first = valid and not s.enc_seen
    pitch, bias, a = s.pitch_rad, s.gyro_bias_rad_s, s.a_m_s2
    # --- the first valid sample starts the pitch at the accelerometer's tilt (a car may boot lying down)
    if first:
        pitch = np.arctan2(-m.accel_x_m_s2, m.accel_z_m_s2) - p.cal_pitch_offset_rad
    # --- pitch Kalman filter: predict
    ang = pitch + dt * (gyro - bias) if valid else pitch
    P00, P01, P10, P11 = s.P00, s.P01, s.P10, s.P11
    n00 = P00 + dt * (dt * P11 - P01 - P10 + p.q_angle)
    n01 = P01 - dt * P11
    n10 = P10 - dt * P11
    n11 = P11 + p.q_bias * dt
    # --- update with the accelerometer's gravity direction, own (encoder) acceleration removed
    K0 = K1 = 0.0
    if valid:
        meas = np.arctan2(a * np.cos(pitch) - m.accel_x_m_s2, m.accel_z_m_s2 - a * np.sin(pitch)) - p.cal_pitch_offset_rad
        y = meas - ang
        S = n00 + p.r_angle
        K0, K1 = n00 / S, n10 / S
        ang = ang + K0 * y
        bias = bias + K1 * y
    s.P00, s.P01, s.P10, s.P11 = n00 - K0 * n00, n01 - K0 * n01, n10 - K1 * n00, n11 - K1 * n01
    s.pitch_rad, s.gyro_bias_rad_s = ang, bias
    # --- encoders: unwrap with modular deltas, then wheel travel x = r (phi_rel + psi)
    if first:
        s.raw_left, s.raw_right, s.enc_seen = enc[0], enc[1], True
    if valid:
        half = ENCODER_MODULUS // 2
        s.counts_left += (enc[0] - s.raw_left + half) % ENCODER_MODULUS - half
        s.counts_right += (enc[1] - s.raw_right + half) % ENCODER_MODULUS - half
        s.raw_left, s.raw_right = enc[0], enc[1]
    x_left = s.x0_m + p.wheel_radius_left_m * (s.counts_left * p.rad_per_count + ang)
    x_right = s.x0_m + p.wheel_radius_right_m * (s.counts_right * p.rad_per_count + ang)
    x_meas = 0.5 * (x_left + x_right)
    # --- alpha-beta filter, predicting with the filtered acceleration
    x, v = s.x_m, s.v_m_s
    x_pred = x + v * dt + 0.5 * a * dt * dt
    v_pred = v + a * dt
    age = min(max(m.sensor_age_s, -2.0 * dt), 2.0 * dt)    # (unstable from about 3 dt: see the notes)
    resid = x_meas + v_pred * age - x_pred if valid else 0.0
    s.x_m = x_pred + p.alpha * resid
    s.v_m_s = v_pred + (p.beta / dt) * resid
    s.a_m_s2 = a + p.accel_blend * ((s.v_m_s - v) / dt - a)
    # --- heading: yaw gyro, pulled slowly to the encoders' differential odometry
    if valid:
        yaw = s.yaw_rad + dt * m.gyro_yaw_rad_s
        s.yaw_rad = yaw + p.yaw_blend * ((x_right - x_left) / p.track_width_m - yaw)
