"""State estimation from raw sensors, vectorised over N cars.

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

import numpy as np

ENCODER_MODULUS = 1 << 24


@dataclass(frozen=True)
class EstimatorParams:
    """Tuning and geometry.

    Attributes
    ----------
    wheel_radius_m, track_width_m : float
    counts_per_rev : int
    a1, b1 : float
        Linear model coefficients, x_ddot = a1 psi + b1 u.
    q_angle, q_bias, r_angle : float
        Kalman filter process noise densities [rad^2/s, rad^2/s^3] and accelerometer angle variance [rad^2].
        The accelerometer also feels the car's own acceleration, so it is trusted only slowly:
        these values settle to a gain of about 0.007 per 5 ms step (a 0.7 s time constant).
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
    a1: float
    b1: float
    q_angle: float = 1e-3
    q_bias: float = 1e-5
    r_angle: float = 1e-1
    alpha: float = 0.35
    beta: float = 0.06
    yaw_blend: float = 0.01
    accel_blend: float = 0.1


@dataclass(frozen=True)
class EstimatorState:
    """(N,) arrays unless noted."""

    pitch_rad: np.ndarray
    gyro_bias_rad_s: np.ndarray
    P: tuple[np.ndarray, np.ndarray, np.ndarray, np.ndarray]  # P00, P01, P10, P11, each (N,)
    counts: np.ndarray            # (N, 2) unwrapped encoder counts, int64
    raw_counts: np.ndarray        # (N, 2) last raw (wrapped) counts, int64
    x_m: np.ndarray
    v_m_s: np.ndarray
    a_m_s2: np.ndarray
    yaw_rad: np.ndarray


def init_estimator(n: int, x0_m: np.ndarray, raw_counts: np.ndarray | None = None) -> EstimatorState:
    """Estimator at rest and upright at x0_m; the first encoder reading defines the zero."""
    raw = np.zeros((n, 2), dtype=np.int64) if raw_counts is None else raw_counts.astype(np.int64)
    P = (np.full(n, 1e-2), np.zeros(n), np.zeros(n), np.full(n, 1e-3))
    z = np.zeros(n)
    return EstimatorState(z.copy(), z.copy(), P, np.zeros((n, 2), dtype=np.int64), raw, np.asarray(x0_m, float).copy(),
                          z.copy(), z.copy(), z.copy())


def estimator_step(p: EstimatorParams, s: EstimatorState, x0_m: np.ndarray, gyro_pitch: np.ndarray,
                   gyro_yaw: np.ndarray, accel_x: np.ndarray, accel_z: np.ndarray, enc_raw: np.ndarray,
                   valid: np.ndarray, dt: float) -> EstimatorState:
    """One estimation step.

    Parameters
    ----------
    p : EstimatorParams
    s : EstimatorState
    x0_m : ndarray
        Position at the encoder zero [m], (N,).
    gyro_pitch, gyro_yaw : ndarray
        Gyro rates [rad/s], (N,).
    accel_x, accel_z : ndarray
        Body-frame specific force [m/s^2], (N,).
    enc_raw : ndarray
        Raw wrapped encoder counts (N, 2): left, right.
    valid : ndarray
        Bool (N,): sensors arrived this period. Invalid cars only predict.
    dt : float
        Step [s].

    Returns
    -------
    EstimatorState
    """
    a_model = s.a_m_s2
    # --- pitch Kalman filter: predict
    rate = gyro_pitch - s.gyro_bias_rad_s
    ang = s.pitch_rad + dt * np.where(valid, rate, 0.0)
    P00, P01, P10, P11 = s.P
    P00 = P00 + dt * (dt * P11 - P01 - P10 + p.q_angle)
    P01 = P01 - dt * P11
    P10 = P10 - dt * P11
    P11 = P11 + p.q_bias * dt
    # --- update with the accelerometer's gravity direction, own acceleration removed
    c, sn = np.cos(s.pitch_rad), np.sin(s.pitch_rad)
    meas = np.arctan2(a_model * c - accel_x, accel_z - a_model * sn)
    y = meas - ang
    S = P00 + p.r_angle
    K0, K1 = P00 / S, P10 / S
    K0, K1 = np.where(valid, K0, 0.0), np.where(valid, K1, 0.0)
    ang = ang + K0 * y
    bias = s.gyro_bias_rad_s + K1 * y
    P = (P00 - K0 * P00, P01 - K0 * P01, P10 - K1 * P00, P11 - K1 * P01)
    # --- encoders: unwrap, then wheel travel x = r (phi_rel + psi)
    raw = np.where(valid[:, None], enc_raw.astype(np.int64), s.raw_counts)
    delta = (raw - s.raw_counts + ENCODER_MODULUS // 2) % ENCODER_MODULUS - ENCODER_MODULUS // 2
    counts = s.counts + delta
    rad_per_count = 2.0 * np.pi / p.counts_per_rev
    wheel = counts * rad_per_count + ang[:, None]
    x_wheels = x0_m[:, None] + p.wheel_radius_m * wheel
    x_meas = 0.5 * (x_wheels[:, 0] + x_wheels[:, 1])
    # --- alpha-beta filter with the model's acceleration as prediction
    x_pred = s.x_m + s.v_m_s * dt + 0.5 * a_model * dt * dt
    v_pred = s.v_m_s + a_model * dt
    resid = np.where(valid, x_meas - x_pred, 0.0)
    x_new = x_pred + p.alpha * resid
    v_new = v_pred + (p.beta / dt) * resid
    a_new = s.a_m_s2 + p.accel_blend * ((v_new - s.v_m_s) / dt - s.a_m_s2)
    # --- heading
    yaw_enc = (x_wheels[:, 1] - x_wheels[:, 0]) / p.track_width_m
    yaw = s.yaw_rad + dt * np.where(valid, gyro_yaw, 0.0)
    yaw = yaw + np.where(valid, p.yaw_blend * (yaw_enc - yaw), 0.0)
    return EstimatorState(ang, bias, P, counts, raw, x_new, v_new, a_new, yaw)
