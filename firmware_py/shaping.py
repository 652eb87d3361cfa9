"""Shaping of the desired signal: speed and acceleration limits so the real car stays upright.

The observer's desired (x_hat, v_hat) can jump (cars start out of formation, the
reference reverses). The shaper follows it with a bounded acceleration and speed,
braking in time (a square-root law on the position gap) so it does not overshoot:
its output (x_s, v_s, a_s) is what the CSI and tracking law see.
"""
from __future__ import annotations

import numpy as np


def shaper_step(x_s: np.ndarray, v_s: np.ndarray, x_hat: np.ndarray, v_hat: np.ndarray, dt: float, *,
                v_max_m_s: float, a_max_m_s2: float, wn_rad_s: float) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    """Advance the shaped desired signal by dt.

    Parameters
    ----------
    x_s, v_s : ndarray
        Shaped position [m] and speed [m/s], (N,).
    x_hat, v_hat : ndarray
        Observer output to follow, (N,).
    dt : float
        Step [s].
    v_max_m_s, a_max_m_s2 : float
        Limits.
    wn_rad_s : float
        Bandwidth of the follower near the target [rad/s].

    Returns
    -------
    (ndarray, ndarray, ndarray)
        New x_s, v_s and the acceleration a_s used over the step [m/s^2].
    """
    e = x_hat - x_s
    a_brake = 0.5 * a_max_m_s2
    closing = np.sign(e) * np.minimum(wn_rad_s * np.abs(e), np.sqrt(2.0 * a_brake * np.abs(e)))
    v_cmd = np.minimum(np.maximum(v_hat + closing, -v_max_m_s), v_max_m_s)
    a = np.minimum(np.maximum(2.0 * wn_rad_s * (v_cmd - v_s), -a_max_m_s2), a_max_m_s2)
    v_new = v_s + a * dt
    x_new = x_s + 0.5 * (v_s + v_new) * dt
    return x_new, v_new, a
