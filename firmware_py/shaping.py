"""Shaping of the desired signal: speed and acceleration limits so the real car stays upright.

The observer's desired (x_hat, v_hat) can jump (cars start out of formation, the
reference reverses). The shaper follows it with a bounded acceleration and speed,
braking in time (a square-root law on the position gap) so it does not overshoot:
its output (x_s, v_s, a_s) is what the CSI and tracking law see.
"""
from __future__ import annotations

import math
from typing import Any

import numba


@numba.njit(cache=True)
def shape_car(p: Any, s: Any) -> None:
    """One car's shaper step, in place on ``s.shp_*`` (compiled; the core's step 5).

    Parameters
    ----------
    p : records.CONFIG record
        Limits ``v_max_m_s``, ``a_max_m_s2``, ``j_max_m_s3`` (the jerk limit keeps the desired pitch,
        which the CSI derives from the acceleration, from stepping), the follower's bandwidth near the
        target ``shaper_wn_rad_s`` [rad/s] and the step ``dt_s`` [s].
    s : records.STATE record
        Follows the observer's (``obs_x_m``, ``obs_v_m_s``); ``shp_x_m`` [m], ``shp_v_m_s`` [m/s] and
        ``shp_a_m_s2`` (the acceleration used over the step) [m/s^2] are updated.
    """
    dt, v_max, a_max, j_max, wn = p.dt_s, p.v_max_m_s, p.a_max_m_s2, p.j_max_m_s3, p.shaper_wn_rad_s
    x_s, v_s, a_s = s.shp_x_m, s.shp_v_m_s, s.shp_a_m_s2
    e = s.obs_x_m - x_s
    a_brake = 0.5 * min(a_max, j_max / wn)
    closing = math.copysign(min(wn * abs(e), math.sqrt(2.0 * a_brake * abs(e))), e) if e != 0.0 else 0.0
    v_cmd = min(max(s.obs_v_m_s + closing, -v_max), v_max)
    a = min(max(2.0 * wn * (v_cmd - v_s), -a_max), a_max)
    # An acceleration a can only be taken back at j_max, gaining a^2 / (2 j) + a dt / 2 more speed on the
    # way down (discrete steps): keep that within the speed limit.
    h = 0.5 * j_max * dt
    a = min(a, math.sqrt(2.0 * j_max * max(v_max - v_s, 0.0) + h * h) - h)
    a = max(a, -(math.sqrt(2.0 * j_max * max(v_max + v_s, 0.0) + h * h) - h))
    dj = j_max * dt
    a = min(max(a, a_s - dj), a_s + dj)
    v_new = min(max(v_s + a * dt, -v_max), v_max)  # only float rounding is left to clip
    s.shp_x_m, s.shp_v_m_s, s.shp_a_m_s2 = x_s + 0.5 * (v_s + v_new) * dt, v_new, a
