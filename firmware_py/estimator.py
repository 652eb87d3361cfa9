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
    enc_seen: np.ndarray | None = None   # (N,) int64: 1 once a valid encoder reading set the zero


def init_estimator(n: int, x0_m: np.ndarray, raw_counts: np.ndarray | None = None) -> EstimatorState:
    """Estimator at rest and upright at x0_m.

    The first valid encoder reading defines the zero (position x0_m), unless ``raw_counts`` gives the
    reading that does.
    """
    raw = np.zeros((n, 2), dtype=np.int64) if raw_counts is None else raw_counts.astype(np.int64)
    seen = np.full(n, 0 if raw_counts is None else 1, dtype=np.int64)
    P = (np.full(n, 1e-2), np.zeros(n), np.zeros(n), np.full(n, 1e-3))
    z = np.zeros(n)
    return EstimatorState(z.copy(), z.copy(), P, np.zeros((n, 2), dtype=np.int64), raw, np.asarray(x0_m, float).copy(),
                          z.copy(), z.copy(), z.copy(), seen)


@numba.njit(cache=True)
def estimate_car(wheel_radius_m: float, track_width_m: float, rad_per_count: float, q_angle: float, q_bias: float,
                 r_angle: float, alpha: float, beta: float, yaw_blend: float, accel_blend: float,
                 pitch: float, bias: float, P00: float, P01: float, P10: float, P11: float,
                 cnt_l: int, cnt_r: int, raw_l: int, raw_r: int, x: float, v: float, a: float, yaw: float,
                 x0_m: float, gyro_pitch: float, gyro_yaw: float, accel_x: float, accel_z: float,
                 enc_l: int, enc_r: int, enc_seen: int, valid: bool, dt: float, age_s: float = 0.0) -> tuple:
    """One car's estimation step on scalars (compiled; called by :func:`estimator_step` and the core kernel).

    ``age_s`` is how long before this step's time the sensors were sampled, s (0 in lockstep and
    ``sim``; in real time a set can be a period old, or a period new when a late cycle reads the next
    one). The encoders' position is carried forward by it at the predicted speed before it corrects
    the prediction, so a stale or early set does not read as a speed change. It is clipped to
    +-2 ``dt``: the carry-forward feeds the estimate's own speed back into its correction, and from
    about 3 ``dt`` on that loop grows faster than the filter damps it (a stuck age of 8 periods
    diverged a car's estimate to inf in 12 s).

    Returns
    -------
    tuple
        New (pitch, bias, P00, P01, P10, P11, cnt_l, cnt_r, raw_l, raw_r, x, v, a, yaw, enc_seen).
        The first valid reading after start (``enc_seen == 0``) is the encoders' zero, not travel, and
        starts the pitch estimate at the accelerometer's tilt (so a car lying down is seen as such and
        the safety state machine refuses to arm it).
    """
    # --- the first valid sample starts the pitch at the accelerometer's tilt (a car may boot lying down)
    if valid and enc_seen == 0:
        pitch = np.arctan2(-accel_x, accel_z)
    # --- pitch Kalman filter: predict
    ang = pitch + dt * (gyro_pitch - bias) if valid else pitch
    n00 = P00 + dt * (dt * P11 - P01 - P10 + q_angle)
    n01 = P01 - dt * P11
    n10 = P10 - dt * P11
    n11 = P11 + q_bias * dt
    # --- update with the accelerometer's gravity direction, own (encoder) acceleration removed
    K0 = K1 = 0.0
    if valid:
        meas = np.arctan2(a * np.cos(pitch) - accel_x, accel_z - a * np.sin(pitch))
        y = meas - ang
        S = n00 + r_angle
        K0, K1 = n00 / S, n10 / S
        ang = ang + K0 * y
        bias = bias + K1 * y
    P00, P01, P10, P11 = n00 - K0 * n00, n01 - K0 * n01, n10 - K1 * n00, n11 - K1 * n01
    # --- encoders: unwrap with modular deltas, then wheel travel x = r (phi_rel + psi)
    if valid and enc_seen == 0:
        raw_l, raw_r, enc_seen = enc_l, enc_r, 1
    if valid:
        half = ENCODER_MODULUS // 2
        cnt_l += (enc_l - raw_l + half) % ENCODER_MODULUS - half
        cnt_r += (enc_r - raw_r + half) % ENCODER_MODULUS - half
        raw_l, raw_r = enc_l, enc_r
    x_left = x0_m + wheel_radius_m * (cnt_l * rad_per_count + ang)
    x_right = x0_m + wheel_radius_m * (cnt_r * rad_per_count + ang)
    x_meas = 0.5 * (x_left + x_right)
    # --- alpha-beta filter, predicting with the filtered acceleration
    x_pred = x + v * dt + 0.5 * a * dt * dt
    v_pred = v + a * dt
    age = min(max(age_s, -2.0 * dt), 2.0 * dt)    # (unstable from about 3 dt: see the docstring)
    resid = x_meas + v_pred * age - x_pred if valid else 0.0
    x_new = x_pred + alpha * resid
    v_new = v_pred + (beta / dt) * resid
    a_new = a + accel_blend * ((v_new - v) / dt - a)
    # --- heading: yaw gyro, pulled slowly to the encoders' differential odometry
    if valid:
        yaw = yaw + dt * gyro_yaw
        yaw = yaw + yaw_blend * ((x_right - x_left) / track_width_m - yaw)
    return ang, bias, P00, P01, P10, P11, cnt_l, cnt_r, raw_l, raw_r, x_new, v_new, a_new, yaw, enc_seen


@numba.njit(cache=True)
def _estimator_loop(wr, tw, rpc, qa, qb, ra, al, be, yb, ab, pitch, bias, P00, P01, P10, P11, counts, raw, x, v, a,
                    yaw, seen, x0, gp, gy, ax, az, enc, valid, dt, age):
    n = pitch.shape[0]
    out = np.empty((10, n))
    s_out = np.empty(n, np.int64)
    c_out = np.empty((n, 2), np.int64)
    r_out = np.empty((n, 2), np.int64)
    for i in range(n):
        (out[0, i], out[1, i], out[2, i], out[3, i], out[4, i], out[5, i], c_out[i, 0], c_out[i, 1], r_out[i, 0],
         r_out[i, 1], out[6, i], out[7, i], out[8, i], out[9, i], s_out[i]) = estimate_car(
            wr, tw, rpc, qa, qb, ra, al, be, yb, ab, pitch[i], bias[i], P00[i], P01[i], P10[i], P11[i],
            counts[i, 0], counts[i, 1], raw[i, 0], raw[i, 1], x[i], v[i], a[i], yaw[i], x0[i], gp[i],
            gy[i], ax[i], az[i], enc[i, 0], enc[i, 1], seen[i], valid[i], dt, age[i])
    return out, c_out, r_out, s_out


def estimator_step(p: EstimatorParams, s: EstimatorState, x0_m: np.ndarray, gyro_pitch: np.ndarray,
                   gyro_yaw: np.ndarray, accel_x: np.ndarray, accel_z: np.ndarray, enc_raw: np.ndarray,
                   valid: np.ndarray, dt: float, sensor_age_s: np.ndarray | None = None) -> EstimatorState:
    """One estimation step for N cars (see :func:`estimate_car`).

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
    sensor_age_s : ndarray, optional
        (N,) how long before the step's time the sensors were sampled [s] (see :func:`estimate_car`);
        default 0.

    Returns
    -------
    EstimatorState
    """
    f = lambda a: np.ascontiguousarray(a, dtype=np.float64)  # noqa: E731
    seen = np.ones(len(s.x_m), np.int64) if s.enc_seen is None else np.ascontiguousarray(s.enc_seen, np.int64)
    out, counts, raw, seen = _estimator_loop(
        p.wheel_radius_m, p.track_width_m, 2.0 * np.pi / p.counts_per_rev, p.q_angle, p.q_bias, p.r_angle, p.alpha,
        p.beta, p.yaw_blend, p.accel_blend, f(s.pitch_rad), f(s.gyro_bias_rad_s), *(f(x) for x in s.P),
        np.ascontiguousarray(s.counts, np.int64), np.ascontiguousarray(s.raw_counts, np.int64), f(s.x_m), f(s.v_m_s),
        f(s.a_m_s2), f(s.yaw_rad), seen, f(x0_m), f(gyro_pitch), f(gyro_yaw), f(accel_x), f(accel_z),
        np.ascontiguousarray(enc_raw, np.int64), np.ascontiguousarray(valid, np.bool_), float(dt),
        np.zeros(len(s.x_m)) if sensor_age_s is None else f(sensor_age_s))
    return EstimatorState(out[0].copy(), out[1].copy(), (out[2].copy(), out[3].copy(), out[4].copy(), out[5].copy()),
                          counts, raw, out[6].copy(), out[7].copy(), out[8].copy(), out[9].copy(), seen)
