"""Shaping of the desired signal: speed and acceleration limits so the real car stays upright.

The observer's desired (x_hat, v_hat) can jump (cars start out of formation, the
reference reverses). The shaper follows it with a bounded acceleration and speed,
braking in time (a square-root law on the position gap) so it does not overshoot:
its output (x_s, v_s, a_s) is what the CSI and tracking law see.
"""
from __future__ import annotations

import math

import numba
import numpy as np


@numba.njit(cache=True)
def shape_car(x_s: float, v_s: float, a_s: float, x_hat: float, v_hat: float, dt: float, v_max_m_s: float,
              a_max_m_s2: float, j_max_m_s3: float, wn_rad_s: float) -> tuple[float, float, float]:
    """One car's shaper step (compiled). Returns (x_s, v_s, a_s)."""
    e = x_hat - x_s
    a_brake = 0.5 * min(a_max_m_s2, j_max_m_s3 / wn_rad_s)
    closing = math.copysign(min(wn_rad_s * abs(e), math.sqrt(2.0 * a_brake * abs(e))), e) if e != 0.0 else 0.0
    v_cmd = min(max(v_hat + closing, -v_max_m_s), v_max_m_s)
    a = min(max(2.0 * wn_rad_s * (v_cmd - v_s), -a_max_m_s2), a_max_m_s2)
    # An acceleration a can only be taken back at j_max, gaining a^2 / (2 j) + a dt / 2 more speed on the
    # way down (discrete steps): keep that within the speed limit.
    h = 0.5 * j_max_m_s3 * dt
    a = min(a, math.sqrt(2.0 * j_max_m_s3 * max(v_max_m_s - v_s, 0.0) + h * h) - h)
    a = max(a, -(math.sqrt(2.0 * j_max_m_s3 * max(v_max_m_s + v_s, 0.0) + h * h) - h))
    dj = j_max_m_s3 * dt
    a = min(max(a, a_s - dj), a_s + dj)
    v_new = min(max(v_s + a * dt, -v_max_m_s), v_max_m_s)  # only float rounding is left to clip
    return x_s + 0.5 * (v_s + v_new) * dt, v_new, a


@numba.njit(cache=True)
def _shaper_loop(x_s, v_s, a_s, x_hat, v_hat, dt, v_max, a_max, j_max, wn):
    n = x_s.shape[0]
    xo, vo, ao = np.empty(n), np.empty(n), np.empty(n)
    for i in range(n):
        xo[i], vo[i], ao[i] = shape_car(x_s[i], v_s[i], a_s[i], x_hat[i], v_hat[i], dt, v_max, a_max, j_max, wn)
    return xo, vo, ao


def shaper_step(x_s: np.ndarray, v_s: np.ndarray, a_s: np.ndarray, x_hat: np.ndarray, v_hat: np.ndarray, dt: float,
                *, v_max_m_s: float, a_max_m_s2: float, j_max_m_s3: float, wn_rad_s: float
                ) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    """Advance the shaped desired signal by dt.

    Parameters
    ----------
    x_s, v_s, a_s : ndarray
        Shaped position [m], speed [m/s] and acceleration of the last step [m/s^2], (N,).
    x_hat, v_hat : ndarray
        Observer output to follow, (N,).
    dt : float
        Step [s].
    v_max_m_s, a_max_m_s2, j_max_m_s3 : float
        Limits of speed, acceleration and jerk. The jerk limit keeps the desired pitch (which
        the CSI derives from the acceleration) from stepping.
    wn_rad_s : float
        Bandwidth of the follower near the target [rad/s].

    Returns
    -------
    (ndarray, ndarray, ndarray)
        New x_s, v_s and the acceleration a_s used over the step [m/s^2].
    """
    f = lambda a: np.ascontiguousarray(a, dtype=np.float64)  # noqa: E731
    return _shaper_loop(f(x_s), f(v_s), f(a_s), f(x_hat), f(v_hat), float(dt), float(v_max_m_s), float(a_max_m_s2),
                        float(j_max_m_s3), float(wn_rad_s))
