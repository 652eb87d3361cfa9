"""The compiled control step of N cars: each car's laws, in the paper's order, on named records.

Each law exists once, in its block's module, and is compiled into this kernel; the tests call the
same functions. One car and N cars run the same per-car arithmetic, so they agree bit for bit.
"""
from __future__ import annotations

import hashlib
import os
import pathlib
from typing import Any

import numba
import numpy as np

from firmware_py.csi import csi_car, csi_rest, desired_state
from firmware_py.estimator import estimate_car
from firmware_py.observers import observer_car
from firmware_py.records import OUTPUT
from firmware_py.safety import Mode, hold_car, is_driving, safety_car
from firmware_py.shaping import shape_car
from firmware_py.tracking import feedforward_torque, heading_hold, integrate_error, split_and_saturate, tracking_law

BLOCKS = ("records.py", "estimator.py", "safety.py", "observers.py", "shaping.py", "csi.py", "tracking.py")


def _refresh_kernel_cache() -> None:
    """Make numba recompile :func:`step_cars` when a block it inlines has changed.

    numba's on-disk cache keys a function on its own file's modification time only, so an edit to
    ``estimator.py`` (say) would leave the cached kernel with the old estimator compiled into it. The
    hash of the blocks' sources is kept beside the cache; when it differs, this file's mtime is bumped,
    which invalidates the kernel's cache entry. (Nothing happens in a read-only checkout.)
    """
    here = pathlib.Path(__file__)
    digest = hashlib.sha256(b"".join((here.parent / d).read_bytes() for d in BLOCKS)).hexdigest()
    stamp = here.parent / "__pycache__" / "kernel_blocks.sha256"
    try:
        if stamp.exists() and stamp.read_text() == digest:
            return
        stamp.parent.mkdir(exist_ok=True)
        stamp.write_text(digest)
        os.utime(here)
    except OSError:
        pass


_refresh_kernel_cache()


@numba.njit(cache=True)
def start_at_estimate(p: Any, s: Any) -> None:
    """A car just armed: observer, shaper and CSI start at the estimate, at rest (no acceleration)."""
    s.obs_x_m, s.obs_v_m_s = s.x_m, s.v_m_s
    s.shp_x_m, s.shp_v_m_s, s.shp_a_m_s2 = s.x_m, s.v_m_s, 0.0
    csi_rest(p, s, s.v_m_s)
    s.xi_m_s = 0.0


@numba.njit(cache=True)
def step_car(p: Any, s: Any, m: Any, enc: np.ndarray, offset_m: float, nb: tuple, o: Any) -> None:
    """One car's control period, in place on its STATE record ``s``; its OUTPUT record ``o`` is written.

    ``p``, ``m``: the CONFIG and INPUT records; ``enc``: (2,) raw encoder counts; ``offset_m``: the car's
    offset [m]; ``nb``: its neighbours' (x [m], v [m/s], offset [m], weight), each (M,).
    """
    estimate_car(p, s, m, enc)                                    # 1. estimate from the raw sensors
    was = s.mode
    safety_car(p, s, m)                                           # 2. safety state machine
    balancing = is_driving(s.mode)                                #    BALANCING or HOLD: the motors on
    if balancing and not is_driving(was):                         # 3. just armed
        start_at_estimate(p, s)
    if s.mode == Mode.HOLD:                                       # 4. the remote's STOP: out of the consensus;
        if was != Mode.HOLD:                                      #    the desired signal stops where the car
            hold_car(p, s)                                        #    can brake to, and stays there
        isolated = False
    else:                                                         #    distributed observer, eq. 11-14
        isolated = observer_car(p, s, m, offset_m, nb)
    shape_car(p, s)                                               # 5. speed, acceleration, jerk limits
    csi_car(p, s)                                                 # 6. causal steady-state inverse, eq. 5-7
    X_d = desired_state(p, s)                                     #    full desired state, eq. 3
    u_d = feedforward_torque(p, s)                                # 7. u_d (0 unless feedforward),
    u, e_x = tracking_law(p, s, m, X_d, u_d)                      #    tracking law, eq. 10,
    tl, tr, sat = split_and_saturate(p, u, heading_hold(p, s, m))  #   heading hold, per wheel, clipped
    if balancing and not sat and abs(e_x) < p.integrate_within_m:  # conditional integration: trims friction
        integrate_error(p, s, e_x)
    if not balancing:                                             # torque zero unless BALANCING or HOLD
        tl = tr = 0.0
        s.obs_x_m, s.obs_v_m_s = s.x_m, 0.0                       # arming starts from where the car is
    s.u_prev_nm = tl + tr
    o.torque_left_nm, o.torque_right_nm, o.enable, o.saturated = tl, tr, balancing, sat and balancing
    o.isolated, o.mode, o.cause, o.u_d_nm = isolated, s.mode, s.cause, u_d
    o.desired[0], o.desired[1], o.desired[2], o.desired[3] = X_d
    o.est_x_m, o.est_v_m_s, o.est_pitch_rad, o.est_yaw_rad = s.x_m, s.v_m_s, s.pitch_rad, s.yaw_rad
    o.obs_x_m, o.obs_v_m_s, o.csi_eta[0], o.csi_eta[1] = s.obs_x_m, s.obs_v_m_s, s.csi_w[0], s.csi_w[1]


@numba.njit(cache=True)
def step_cars(cfg: np.ndarray, offsets: np.ndarray, state: np.ndarray, inp: np.ndarray, enc: np.ndarray,
              nb: tuple) -> tuple:
    """N cars' control period: a new state (``state`` is left as it was) and the outputs.

    ``cfg`` is a :data:`records.CONFIG` array, one row for all cars (1,) or one per car (N,); ``offsets``
    (N,) [m]; ``state``, ``inp`` (N,) STATE and INPUT arrays; ``enc`` (N, 2) int64 raw encoder counts;
    ``nb`` the (N, M) neighbour arrays (x [m], v [m/s], offset [m], weight).
    """
    per_car = cfg.shape[0] > 1
    s = state.copy()
    out = np.zeros(s.shape[0], OUTPUT)
    nb_x, nb_v, nb_off, nb_w = nb
    for c in range(s.shape[0]):
        p = cfg[c] if per_car else cfg[0]
        step_car(p, s[c], inp[c], enc[c], offsets[c], (nb_x[c], nb_v[c], nb_off[c], nb_w[c]), out[c])
    return s, out
