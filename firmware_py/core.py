"""The control core: one pure step for N cars.

``step(cfg, state, inputs, dt) -> (state, outputs)`` reads no clock, opens no
socket and logs nothing. The order inside a step:

1. estimate the state from the raw sensors;
2. advance the safety state machine;
3. (cars that were just armed) start observer, shaper and CSI at the estimate;
4. distributed observer on neighbours' beacons and the reference;
5. shape the desired signal (speed and acceleration limits);
6. causal steady-state inverse -> full desired state X_d;
7. u = u_d + K (X_d - X), heading hold, split per wheel, saturate; zero unless BALANCING.
"""
from __future__ import annotations

from dataclasses import dataclass, replace

import numpy as np

from firmware_py.csi import CsiDesign, csi_forcing, csi_steady_state, csi_step, design_csi, desired_state
from firmware_py.estimator import EstimatorParams, EstimatorState, estimator_step, init_estimator
from firmware_py.model import LinearModel, model_from_params
from firmware_py.observers import Neighbours, ObserverGains, RefInput, observer_step
from firmware_py.safety import FaultCause, Mode, safety_step
from firmware_py.shaping import shaper_step
from firmware_py.tracking import heading_hold, lqi_gain, lqr_gain, placement_gain, split_and_saturate, tracking_torque


INTEGRATE_WITHIN_M = 0.1


@dataclass(frozen=True)
class CoreConfig:
    """Everything the step needs that does not change while running."""

    model: LinearModel
    K: np.ndarray
    k_i: float
    integral_limit_m_s: float
    csi: CsiDesign
    est: EstimatorParams
    observer: str
    gains: ObserverGains
    offsets_m: np.ndarray
    torque_max_nm: float
    v_max_m_s: float
    a_max_m_s2: float
    j_max_m_s3: float
    shaper_wn_rad_s: float
    heading_kp_nm_rad: float
    heading_kd_nm_s_rad: float
    feedforward: bool
    fault_pitch_rad: float
    sensor_timeout_periods: int


def make_config(scenario: object, car: object, robot_ids: list[str] | None = None) -> CoreConfig:
    """Build the core's configuration for some of a scenario's cars.

    Parameters
    ----------
    scenario : tools.scenario.Scenario
    car : sim_plant.params.CarParams
        The controller's knowledge of the car (nominal parameters).
    robot_ids : list of str, optional
        The cars this core runs (default: all, in scenario order).
    """
    sc = scenario
    ids = robot_ids or [r.id for r in sc.robots]  # type: ignore[attr-defined]
    by_id = {r.id: r for r in sc.robots}  # type: ignore[attr-defined]
    m = model_from_params(car)
    ctl = sc.controller  # type: ignore[attr-defined]
    dt = 1.0 / sc.rates.control_hz  # type: ignore[attr-defined]
    k_i = 0.0
    if ctl.method == "place":
        K = placement_gain(m.A, m.B, ctl.poles)
    elif ctl.integral_weight > 0:
        K, k_i = lqi_gain(m.A, m.B, ctl.q, ctl.integral_weight, ctl.r, dt)
    else:
        K = lqr_gain(m.A, m.B, ctl.q, ctl.r, dt)
    g = sc.gains  # type: ignore[attr-defined]
    lim = sc.limits  # type: ignore[attr-defined]
    return CoreConfig(
        model=m, K=K, k_i=k_i, integral_limit_m_s=ctl.integral_limit_m_s, csi=design_csi(m.D, m.G, g.csi_poles),
        est=EstimatorParams(car.wheel_radius_m, car.track_width_m, car.counts_per_rev, m.a1, m.b1),  # type: ignore[attr-defined]
        observer=sc.observer,  # type: ignore[attr-defined]
        gains=ObserverGains(g.k, g.k_bx, g.k_bv, g.k_b, g.gamma, g.k_B, g.k_BX, g.k_BV, 0.5 * lim.a_max_m_s2),
        offsets_m=np.array([by_id[i].offset_m for i in ids]),
        torque_max_nm=car.torque_max_nm,  # type: ignore[attr-defined]
        v_max_m_s=lim.v_max_m_s, a_max_m_s2=lim.a_max_m_s2, j_max_m_s3=lim.j_max_m_s3, shaper_wn_rad_s=lim.shaper_wn_rad_s,
        heading_kp_nm_rad=ctl.heading_kp_nm_rad, heading_kd_nm_s_rad=ctl.heading_kd_nm_s_rad,
        feedforward=ctl.feedforward, fault_pitch_rad=lim.fault_pitch_rad,
        sensor_timeout_periods=lim.sensor_timeout_periods)


@dataclass(frozen=True)
class CoreState:
    """State of N cars' cores; every field is an (N,) or (N, k) array."""

    est: EstimatorState
    x0_m: np.ndarray
    obs_x_m: np.ndarray
    obs_v_m_s: np.ndarray
    shp_x_m: np.ndarray
    shp_v_m_s: np.ndarray
    shp_a_m_s2: np.ndarray
    csi_w: np.ndarray      # (N, 4)
    csi_q: np.ndarray      # (N, 2)
    xi_m_s: np.ndarray     # integral of the position error [m s]
    u_prev_nm: np.ndarray
    mode: np.ndarray
    cause: np.ndarray
    missed: np.ndarray


def init_state(x0_m: np.ndarray) -> CoreState:
    """Cores in STANDBY at known start positions x0_m (N,) [m]."""
    x0 = np.asarray(x0_m, dtype=float).copy()
    n = len(x0)
    z = np.zeros(n)
    return CoreState(init_estimator(n, x0), x0, x0.copy(), z.copy(), x0.copy(), z.copy(), z.copy(), np.zeros((n, 4)),
                     np.zeros((n, 2)), z.copy(), z.copy(), np.full(n, int(Mode.STANDBY), dtype=np.int64),
                     np.zeros(n, dtype=np.int64), np.zeros(n, dtype=np.int64))


@dataclass(frozen=True)
class CoreInputs:
    """One control period's inputs for N cars.

    Attributes
    ----------
    gyro_pitch_rad_s, gyro_yaw_rad_s, accel_x_m_s2, accel_z_m_s2 : ndarray
        (N,) decoded IMU values.
    enc_counts : ndarray
        (N, 2) decoded (wrapping) encoder counts.
    sensors_valid : ndarray
        (N,) bool: a complete, valid sensor set arrived this period.
    neighbours : Neighbours
        Beacons from step k-1 or earlier.
    reference : RefInput
    bus_off, driver_fault, arm, disarm : ndarray
        (N,) bool events.
    """

    gyro_pitch_rad_s: np.ndarray
    gyro_yaw_rad_s: np.ndarray
    accel_x_m_s2: np.ndarray
    accel_z_m_s2: np.ndarray
    enc_counts: np.ndarray
    sensors_valid: np.ndarray
    neighbours: Neighbours
    reference: RefInput
    bus_off: np.ndarray
    driver_fault: np.ndarray
    arm: np.ndarray
    disarm: np.ndarray


@dataclass(frozen=True)
class CoreOutputs:
    """One control period's outputs for N cars ((N,) arrays unless noted)."""

    torque_left_nm: np.ndarray
    torque_right_nm: np.ndarray
    enable: np.ndarray
    saturated: np.ndarray
    mode: np.ndarray
    cause: np.ndarray
    desired: np.ndarray        # (N, 4): x_d, v_d, psi_d, psi_dot_d
    u_d_nm: np.ndarray
    est_x_m: np.ndarray
    est_v_m_s: np.ndarray
    est_pitch_rad: np.ndarray
    est_yaw_rad: np.ndarray
    obs_x_m: np.ndarray
    obs_v_m_s: np.ndarray
    csi_eta: np.ndarray        # (N, 2)
    isolated: np.ndarray


def step(cfg: CoreConfig, s: CoreState, inp: CoreInputs, dt: float) -> tuple[CoreState, CoreOutputs]:
    """Advance N cars' control cores by one control period.

    Parameters
    ----------
    cfg : CoreConfig
    s : CoreState
    inp : CoreInputs
    dt : float
        Control period [s].

    Returns
    -------
    (CoreState, CoreOutputs)
    """
    m = cfg.model
    est = estimator_step(cfg.est, s.est, s.x0_m, inp.gyro_pitch_rad_s, inp.gyro_yaw_rad_s, inp.accel_x_m_s2,
                         inp.accel_z_m_s2, inp.enc_counts, inp.sensors_valid, dt)
    mode, cause, missed = safety_step(s.mode, s.cause, s.missed, pitch_rad=est.pitch_rad,
                                      sensors_valid=inp.sensors_valid, bus_off=inp.bus_off,
                                      driver_fault=inp.driver_fault, arm=inp.arm, disarm=inp.disarm,
                                      fault_pitch_rad=cfg.fault_pitch_rad, timeout_periods=cfg.sensor_timeout_periods)
    balancing = mode == Mode.BALANCING
    armed_now = balancing & (s.mode != Mode.BALANCING)
    obs_x, obs_v, shp_x, shp_v, shp_a = s.obs_x_m, s.obs_v_m_s, s.shp_x_m, s.shp_v_m_s, s.shp_a_m_s2
    csi_w, csi_q = s.csi_w, s.csi_q
    if np.any(armed_now):
        obs_x = np.where(armed_now, est.x_m, obs_x)
        obs_v = np.where(armed_now, est.v_m_s, obs_v)
        shp_x = np.where(armed_now, est.x_m, shp_x)
        shp_v = np.where(armed_now, est.v_m_s, shp_v)
        shp_a = np.where(armed_now, 0.0, shp_a)
        csi_w = np.where(armed_now[:, None], csi_steady_state(cfg.csi, est.v_m_s), csi_w)
        csi_q = np.where(armed_now[:, None], csi_forcing(cfg.csi, est.v_m_s, np.zeros_like(est.v_m_s)), csi_q)
    nb = inp.neighbours
    isolated = (nb.weight.sum(axis=1) == 0) & (inp.reference.weight == 0)
    obs_x, obs_v = observer_step(cfg.observer, cfg.gains, obs_x, obs_v, cfg.offsets_m, nb, inp.reference, dt)
    shp_x, shp_v, shp_a = shaper_step(shp_x, shp_v, shp_a, obs_x, obs_v, dt, v_max_m_s=cfg.v_max_m_s,
                                      a_max_m_s2=cfg.a_max_m_s2, j_max_m_s3=cfg.j_max_m_s3,
                                      wn_rad_s=cfg.shaper_wn_rad_s)
    q = csi_forcing(cfg.csi, shp_v, shp_a)
    csi_w = csi_step(cfg.csi, csi_w, csi_q, q, dt)
    X_d = desired_state(m.b1, m.b2, shp_x, shp_v, csi_w)
    if cfg.feedforward:
        psi_dd_d = -cfg.csi.C1 * csi_w[:, 2] - cfg.csi.C0 * csi_w[:, 0] - q[:, 0]
        u_d = (psi_dd_d - m.a2 * X_d[:, 2]) / m.b2
    else:
        u_d = np.zeros_like(shp_x)
    X = np.stack([est.x_m, est.v_m_s, est.pitch_rad, inp.gyro_pitch_rad_s - est.gyro_bias_rad_s], axis=1)
    xi = np.where(armed_now, 0.0, s.xi_m_s)
    u = tracking_torque(cfg.K, X_d, X, u_d, cfg.k_i, xi)
    diff = heading_hold(est.yaw_rad, inp.gyro_yaw_rad_s, cfg.heading_kp_nm_rad, cfg.heading_kd_nm_s_rad)
    tl, tr, sat = split_and_saturate(u, diff, cfg.torque_max_nm)
    # integrate only while balancing, not saturated and near the desired position (conditional
    # integration: the integral trims friction, it must not wind up during large transients)
    grow = balancing & ~sat & (np.abs(X_d[:, 0] - X[:, 0]) < INTEGRATE_WITHIN_M)
    xi = np.where(grow, np.minimum(np.maximum(xi + (X_d[:, 0] - X[:, 0]) * dt, -cfg.integral_limit_m_s),
                                   cfg.integral_limit_m_s), xi)
    tl = np.where(balancing, tl, 0.0)
    tr = np.where(balancing, tr, 0.0)
    # keep the observer where the car is while it is not balancing, so arming starts from rest
    idle = ~balancing
    obs_x = np.where(idle, est.x_m, obs_x)
    obs_v = np.where(idle, 0.0, obs_v)
    new = CoreState(est, s.x0_m, obs_x, obs_v, shp_x, shp_v, shp_a, csi_w, q, xi, tl + tr, mode, cause, missed)
    out = CoreOutputs(tl, tr, balancing, sat & balancing, mode, cause, X_d, u_d, est.x_m, est.v_m_s, est.pitch_rad,
                      est.yaw_rad, obs_x, obs_v, csi_w[:, 0:2].copy(), isolated)
    return new, out


__all__ = ["CoreConfig", "CoreState", "CoreInputs", "CoreOutputs", "make_config", "init_state", "step", "Mode",
           "FaultCause", "Neighbours", "RefInput", "replace"]
