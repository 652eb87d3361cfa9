"""Shaping of the desired signal: speed and acceleration limits so the real car stays upright.

The observer's desired (x_hat, v_hat) can jump (cars start out of formation, the
reference reverses). The shaper follows it with a bounded acceleration and speed,
braking in time (a square-root law on the position gap) so it does not overshoot:
its output (x_s, v_s, a_s) is what the CSI and tracking law see.
"""
from __future__ import annotations

import numpy as np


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
    e = x_hat - x_s
    a_brake = 0.5 * min(a_max_m_s2, j_max_m_s3 / wn_rad_s)
    closing = np.sign(e) * np.minimum(wn_rad_s * np.abs(e), np.sqrt(2.0 * a_brake * np.abs(e)))
    v_cmd = np.minimum(np.maximum(v_hat + closing, -v_max_m_s), v_max_m_s)
    a = np.minimum(np.maximum(2.0 * wn_rad_s * (v_cmd - v_s), -a_max_m_s2), a_max_m_s2)
    dj = j_max_m_s3 * dt
    a = np.minimum(np.maximum(a, a_s - dj), a_s + dj)
    v_new = v_s + a * dt
    x_new = x_s + 0.5 * (v_s + v_new) * dt
    return x_new, v_new, a
