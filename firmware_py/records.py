"""The control core's named records: configuration, per-car state, inputs and outputs.

Numpy structured dtypes, which numba compiles to plain C structs: the kernel reads ``p.k_i`` or
``s.pitch_rad`` at a fixed offset, as fast as an indexed column, and Python sees the same memory as
``state["pitch_rad"]`` without a copy. A field's name carries its unit; array fields hold a vector or
matrix of the design (``K``, ``csi_Phi``). The dtypes are aligned (``align=True``), as a C compiler
would lay the structs out, so every float is read at its natural alignment.
"""
from __future__ import annotations

import numpy as np

F8, I8, B1 = np.float64, np.int64, np.bool_

CONFIG = np.dtype([
    ("dt_s", F8),   # the control step every law below advances by [s]
    # estimator (firmware_py.estimator.EstimatorParams)
    ("wheel_radius_m", F8), ("track_width_m", F8), ("rad_per_count", F8), ("q_angle", F8), ("q_bias", F8),
    ("r_angle", F8), ("alpha", F8), ("beta", F8), ("yaw_blend", F8), ("accel_blend", F8),
    # calibration (a car file's calibration section; zero offsets and the nominal radius by default)
    ("cal_gyro_bias_rad_s", F8), ("cal_pitch_offset_rad", F8), ("wheel_radius_left_m", F8),
    ("wheel_radius_right_m", F8),
    # safety
    ("fault_pitch_rad", F8), ("sensor_timeout_periods", I8),
    # observer (firmware_py.observers.Observer) and its gains, named as in the paper
    ("observer", I8), ("k", F8), ("k_bx", F8), ("k_bv", F8), ("k_b", F8), ("gamma", F8), ("k_B", F8),
    ("k_BX", F8), ("k_BV", F8), ("stop_decel_m_s2", F8),
    # shaper
    ("v_max_m_s", F8), ("a_max_m_s2", F8), ("j_max_m_s3", F8), ("shaper_wn_rad_s", F8),
    # CSI (eq. 5-7): s^2 + C1 s + C0, its first-order-hold step at the control period, forcing and rest
    ("C1", F8), ("C0", F8), ("csi_Phi", F8, (4, 4)), ("csi_G0", F8, (4, 2)), ("csi_G1", F8, (4, 2)),
    ("csi_pi1", F8, (2,)), ("csi_pi0", F8, (2,)), ("csi_rest", F8, (2,)),
    # model (eq. 3) and tracking law (eq. 10)
    ("a2", F8), ("b1", F8), ("b2", F8), ("K", F8, (4,)), ("k_i", F8), ("k_u", F8), ("integral_limit_m_s", F8),
    ("integrate_within_m", F8), ("torque_max_nm", F8), ("heading_kp_nm_rad", F8), ("heading_kd_nm_s_rad", F8),
    ("feedforward", B1),
], align=True)
"""Constants of one car's laws: a core holds one row for all its cars, or one row per car
(:class:`firmware_py.core.FleetConfig`), so a new field is per car with no further change. ``csi_pi1``/``csi_pi0`` are g P_i1[:, 0] and g P_i0[:, 0] with
g = b2/b1 (G picks the speed); ``csi_rest`` is -D^-1 G[:, 1], the filter's rest state per unit speed."""

STATE = np.dtype([
    # estimator
    ("pitch_rad", F8), ("gyro_bias_rad_s", F8), ("P00", F8), ("P01", F8), ("P10", F8), ("P11", F8),
    ("counts_left", I8), ("counts_right", I8), ("raw_left", I8), ("raw_right", I8), ("enc_seen", B1),
    ("x_m", F8), ("v_m_s", F8), ("a_m_s2", F8), ("yaw_rad", F8), ("x0_m", F8),
    # safety
    ("mode", I8), ("cause", I8), ("missed", I8),
    # observer, shaper, CSI, tracking
    ("obs_x_m", F8), ("obs_v_m_s", F8), ("shp_x_m", F8), ("shp_v_m_s", F8), ("shp_a_m_s2", F8),
    ("csi_w", F8, (4,)), ("csi_q", F8, (2,)), ("xi_m_s", F8), ("u_prev_nm", F8),
], align=True)
"""One car's state. ``counts_*`` are the unwrapped encoder counts, ``raw_*`` the last wrapped reading;
``csi_w`` = (eta1, eta2, eta1', eta2') and ``csi_q`` the forcing of the last step; ``xi_m_s`` the
position-error integral; ``u_prev_nm`` the command of the last step (it acts during this one)."""

INPUT = np.dtype([
    ("gyro_pitch_rad_s", F8), ("gyro_yaw_rad_s", F8), ("accel_x_m_s2", F8), ("accel_z_m_s2", F8),
    ("sensors_valid", B1), ("bus_off", B1), ("driver_fault", B1), ("arm", B1), ("disarm", B1), ("stop", B1),
    ("kill", B1),
    ("ref_x_m", F8), ("ref_v_m_s", F8), ("ref_weight", F8), ("sensor_age_s", F8),
], align=True)
"""One car's inputs of one period (encoder counts and neighbours' beacons come as arrays beside them)."""

OUTPUT = np.dtype([
    ("torque_left_nm", F8), ("torque_right_nm", F8), ("enable", B1), ("saturated", B1), ("isolated", B1),
    ("mode", I8), ("cause", I8), ("desired", F8, (4,)), ("u_d_nm", F8),
    ("est_x_m", F8), ("est_v_m_s", F8), ("est_pitch_rad", F8), ("est_yaw_rad", F8),
    ("obs_x_m", F8), ("obs_v_m_s", F8), ("csi_eta", F8, (2,)),
], align=True)
"""One car's outputs of one period. ``desired`` = X_d = (x_d, v_d, psi_d, psi_dot_d); ``isolated``: it
heard no fresh neighbour and no reference."""
