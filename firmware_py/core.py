"""The control core: one pure step for N cars.

``step(cfg, state, inputs, dt) -> (state, outputs)`` reads no clock, opens no
socket and logs nothing. It runs as one compiled kernel (:func:`_kernel`) that
loops over the cars and calls each building block's per-car function
(:func:`firmware_py.estimator.estimate_car`, :func:`firmware_py.safety.safety_car`,
:func:`firmware_py.observers.observer_car`, :func:`firmware_py.shaping.shape_car`,
:func:`firmware_py.csi.csi_car`), the same functions the blocks' array APIs use.
One car and N cars run the same per-car arithmetic, so they agree bit for bit.
State and outputs are packed arrays with named columns (like a C struct per car).

The order inside a step:

1. estimate the state from the raw sensors;
2. advance the safety state machine;
3. (cars that were just armed) start observer, shaper and CSI at the estimate;
4. distributed observer on neighbours' beacons and the reference;
5. shape the desired signal (speed and acceleration limits);
6. causal steady-state inverse -> full desired state X_d;
7. u = u_d + K (X_d - X) - k_i xi - k_u u_prev, heading hold, split per wheel, saturate; zero unless
   BALANCING. The command acts from the next control period on (the real loop's sample delay), which
   the discrete LQR design includes (:func:`firmware_py.tracking.delayed_lqi_gain`).
"""
from __future__ import annotations

from dataclasses import dataclass, field, replace

import numba
import numpy as np

from base.car import CarModel
from base.config import Scenario

from firmware_py.csi import CsiDesign, csi_car, design_csi, foh_matrices
from firmware_py.estimator import EstimatorParams, EstimatorState, estimate_car
from firmware_py.model import LinearModel, model_from_params
from firmware_py.observers import Neighbours, ObserverGains, RefInput, gains_vector, kind_code, observer_car
from firmware_py.safety import FaultCause, Mode, safety_car
from firmware_py.shaping import shape_car
from firmware_py.tracking import delayed_lqi_gain, delayed_placement_gain


INTEGRATE_WITHIN_M = 0.1


@dataclass(frozen=True)
class CoreConfig:
    """Everything the step needs that does not change while running."""

    model: LinearModel
    K: np.ndarray
    k_i: float
    k_u: float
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
    dt_s: float = 0.005
    kernel: tuple = field(default=(), repr=False, compare=False)

    def __post_init__(self) -> None:
        object.__setattr__(self, "offsets_m", np.ascontiguousarray(self.offsets_m, dtype=np.float64))
        object.__setattr__(self, "kernel", _kernel_args(self))


def make_config(scenario: Scenario, car: CarModel, robot_ids: list[str] | None = None) -> CoreConfig:
    """Build the core's configuration for some of a scenario's cars.

    Parameters
    ----------
    scenario : base.config.Scenario
    car : base.car.CarModel
        The controller's knowledge of the car: its nominal parameters.
    robot_ids : list of str, optional
        The cars this core runs (default: all, in scenario order).
    """
    sc = scenario
    ids = robot_ids or [r.id for r in sc.robots]
    by_id = {r.id: r for r in sc.robots}
    m = model_from_params(car)
    ctl = sc.controller
    dt = 1.0 / sc.rates.control_hz
    k_i = k_u = 0.0
    if ctl.method == "place":  # on the sampled loop with its command delay, like the LQR
        K, k_u = delayed_placement_gain(m.A, m.B, ctl.poles, dt)
    else:  # discrete LQR with the loop's one-sample command delay (and the integral when weighted)
        K, k_i, k_u = delayed_lqi_gain(m.A, m.B, ctl.q, ctl.integral_weight, ctl.r, dt)
    g = sc.gains
    lim = sc.limits
    return CoreConfig(
        model=m, K=K, k_i=k_i, k_u=k_u, integral_limit_m_s=ctl.integral_limit_m_s, csi=design_csi(m.D, m.G, g.csi_poles),
        est=EstimatorParams(car.wheel_radius_m, car.track_width_m, car.counts_per_rev),
        observer=sc.observer,
        gains=ObserverGains.from_attrs(g, stop_decel_m_s2=0.5 * lim.a_max_m_s2),
        offsets_m=np.array([by_id[i].offset_m for i in ids]),
        torque_max_nm=car.torque_max_nm,
        v_max_m_s=lim.v_max_m_s, a_max_m_s2=lim.a_max_m_s2, j_max_m_s3=lim.j_max_m_s3, shaper_wn_rad_s=lim.shaper_wn_rad_s,
        heading_kp_nm_rad=ctl.heading_kp_nm_rad, heading_kd_nm_s_rad=ctl.heading_kd_nm_s_rad,
        feedforward=ctl.feedforward, fault_pitch_rad=lim.fault_pitch_rad,
        sensor_timeout_periods=lim.sensor_timeout_periods, dt_s=dt)


# ---------------------------------------------------------------- packed state, inputs and outputs
# float state columns
(F_PITCH, F_BIAS, F_P00, F_P01, F_P10, F_P11, F_X, F_V, F_A, F_YAW, F_X0, F_OBS_X, F_OBS_V, F_SHP_X, F_SHP_V,
 F_SHP_A, F_W0, F_W1, F_W2, F_W3, F_Q0, F_Q1, F_XI, F_UPREV) = range(24)
NF = 24
# int state columns
I_CNT_L, I_CNT_R, I_RAW_L, I_RAW_R, I_MODE, I_CAUSE, I_MISSED, I_ENC_SEEN = range(8)
NI = 8
# float input columns
(N_GP, N_GY, N_AX, N_AZ, N_VALID, N_BUS_OFF, N_DRV, N_ARM, N_DISARM, N_REF_X, N_REF_V, N_REF_W, N_AGE) = range(13)
NIN = 13
# output columns
(O_TL, O_TR, O_ENABLE, O_SAT, O_MODE, O_CAUSE, O_XD, O_VD, O_PSID, O_PSIDOTD, O_UD, O_EST_X, O_EST_V, O_EST_PITCH,
 O_EST_YAW, O_OBS_X, O_OBS_V, O_ETA1, O_ETA2, O_ISOLATED) = range(20)
NO = 20


class CoreState:
    """State of N cars' cores: packed arrays ``f`` (N, NF) and ``i`` (N, NI), read through named views."""

    __slots__ = ("f", "i")

    def __init__(self, f: np.ndarray, i: np.ndarray) -> None:
        self.f, self.i = f, i

    def __len__(self) -> int:
        return self.f.shape[0]

    @property
    def est(self) -> EstimatorState:
        f, i = self.f, self.i
        return EstimatorState(f[:, F_PITCH], f[:, F_BIAS], (f[:, F_P00], f[:, F_P01], f[:, F_P10], f[:, F_P11]),
                              i[:, I_CNT_L:I_CNT_R + 1], i[:, I_RAW_L:I_RAW_R + 1], f[:, F_X], f[:, F_V], f[:, F_A],
                              f[:, F_YAW], i[:, I_ENC_SEEN])

    x0_m = property(lambda s: s.f[:, F_X0])
    obs_x_m = property(lambda s: s.f[:, F_OBS_X])
    obs_v_m_s = property(lambda s: s.f[:, F_OBS_V])
    shp_x_m = property(lambda s: s.f[:, F_SHP_X])
    shp_v_m_s = property(lambda s: s.f[:, F_SHP_V])
    shp_a_m_s2 = property(lambda s: s.f[:, F_SHP_A])
    csi_w = property(lambda s: s.f[:, F_W0:F_W3 + 1])
    csi_q = property(lambda s: s.f[:, F_Q0:F_Q1 + 1])
    xi_m_s = property(lambda s: s.f[:, F_XI])
    u_prev_nm = property(lambda s: s.f[:, F_UPREV])
    mode = property(lambda s: s.i[:, I_MODE])
    cause = property(lambda s: s.i[:, I_CAUSE])
    missed = property(lambda s: s.i[:, I_MISSED])


def init_state(x0_m: np.ndarray) -> CoreState:
    """Cores in STANDBY at known start positions x0_m (N,) [m]; the first encoder reading is the zero."""
    x0 = np.asarray(x0_m, dtype=float)
    n = len(x0)
    f = np.zeros((n, NF))
    f[:, F_P00], f[:, F_P11] = 1e-2, 1e-3
    f[:, F_X] = f[:, F_X0] = f[:, F_OBS_X] = f[:, F_SHP_X] = x0
    i = np.zeros((n, NI), dtype=np.int64)
    i[:, I_MODE] = int(Mode.STANDBY)
    return CoreState(f, i)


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
    sensor_age_s : ndarray or None
        (N,) how long before the step's time the sensors were sampled [s]; None: 0 (lockstep, sim).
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
    sensor_age_s: np.ndarray | None = None

    def packed(self) -> np.ndarray:
        """The (N, NIN) float array the kernel reads."""
        age = np.zeros(len(self.gyro_pitch_rad_s)) if self.sensor_age_s is None else self.sensor_age_s
        return np.stack([self.gyro_pitch_rad_s, self.gyro_yaw_rad_s, self.accel_x_m_s2, self.accel_z_m_s2,
                         self.sensors_valid, self.bus_off, self.driver_fault, self.arm, self.disarm,
                         self.reference.x_m, self.reference.v_m_s, self.reference.weight, age],
                        axis=1).astype(np.float64)


class CoreOutputs:
    """One control period's outputs for N cars: a packed (N, NO) array read through named views."""

    __slots__ = ("o",)

    def __init__(self, o: np.ndarray) -> None:
        self.o = o

    torque_left_nm = property(lambda s: s.o[:, O_TL])
    torque_right_nm = property(lambda s: s.o[:, O_TR])
    enable = property(lambda s: s.o[:, O_ENABLE] > 0.5)
    saturated = property(lambda s: s.o[:, O_SAT] > 0.5)
    mode = property(lambda s: s.o[:, O_MODE].astype(np.int64))
    cause = property(lambda s: s.o[:, O_CAUSE].astype(np.int64))
    desired = property(lambda s: s.o[:, O_XD:O_PSIDOTD + 1])     # (N, 4): x_d, v_d, psi_d, psi_dot_d
    u_d_nm = property(lambda s: s.o[:, O_UD])
    est_x_m = property(lambda s: s.o[:, O_EST_X])
    est_v_m_s = property(lambda s: s.o[:, O_EST_V])
    est_pitch_rad = property(lambda s: s.o[:, O_EST_PITCH])
    est_yaw_rad = property(lambda s: s.o[:, O_EST_YAW])
    obs_x_m = property(lambda s: s.o[:, O_OBS_X])
    obs_v_m_s = property(lambda s: s.o[:, O_OBS_V])
    csi_eta = property(lambda s: s.o[:, O_ETA1:O_ETA2 + 1])     # (N, 2)
    isolated = property(lambda s: s.o[:, O_ISOLATED] > 0.5)


def _kernel_args(cfg: CoreConfig) -> tuple:
    """Everything constant the kernel takes, computed once per configuration."""
    m, c, e = cfg.model, cfg.csi, cfg.est
    Phi, G0, G1 = foh_matrices(c.C1, c.C0, float(cfg.dt_s))
    g = c.G[0, 1]
    ss = -(np.linalg.inv(c.D) @ c.G[:, 1])           # CSI rest state per unit speed: eta = -D^-1 G xi
    est = np.array([e.wheel_radius_m, e.track_width_m, 2.0 * np.pi / e.counts_per_rev, e.q_angle, e.q_bias,
                    e.r_angle, e.alpha, e.beta, e.yaw_blend, e.accel_blend])
    ctl = np.array([m.b1, m.b2, m.a2, c.C1, c.C0, cfg.k_i, cfg.integral_limit_m_s, cfg.torque_max_nm,
                    cfg.heading_kp_nm_rad, cfg.heading_kd_nm_s_rad, float(cfg.feedforward), cfg.v_max_m_s,
                    cfg.a_max_m_s2, cfg.j_max_m_s3, cfg.shaper_wn_rad_s, cfg.fault_pitch_rad, INTEGRATE_WITHIN_M, cfg.k_u])
    return (est, ctl, np.ascontiguousarray(cfg.K, np.float64), np.ascontiguousarray(Phi), np.ascontiguousarray(G0),
            np.ascontiguousarray(G1), g * np.ascontiguousarray(c.Pi1[:, 0]), g * np.ascontiguousarray(c.Pi0[:, 0]),
            np.ascontiguousarray(ss), gains_vector(cfg.gains), kind_code(cfg.observer), int(cfg.sensor_timeout_periods))


def _refresh_kernel_cache() -> None:
    """Make numba recompile :func:`_kernel` when a block it inlines has changed.

    numba's on-disk cache keys a function on its own file's modification time only, so an edit to
    ``estimator.py`` (say) would leave the cached kernel with the old estimator compiled into it. The
    hash of the blocks' sources is kept beside the cache; when it differs, this file's mtime is bumped,
    which invalidates the kernel's cache entry. (Nothing happens in a read-only checkout.)
    """
    import hashlib
    import os
    import pathlib

    here = pathlib.Path(__file__)
    deps = ("estimator.py", "safety.py", "observers.py", "shaping.py", "csi.py")
    digest = hashlib.sha256(b"".join((here.parent / d).read_bytes() for d in deps)).hexdigest()
    stamp = here.parent / "__pycache__" / "core_kernel_blocks.sha256"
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
def _kernel(est, ctl, K, Phi, G0, G1, pi1, pi0, ss, gv, kind, timeout, offsets, f_in, i_in, inp, enc, nbx, nbv, nboff,
            nbw, dt):
    n = f_in.shape[0]
    f = f_in.copy()
    iv = i_in.copy()
    o = np.zeros((n, NO))
    b1, b2, a2, C1, C0, k_i, xi_lim, tmax = ctl[0], ctl[1], ctl[2], ctl[3], ctl[4], ctl[5], ctl[6], ctl[7]
    hkp, hkd, ff, vmax, amax, jmax, wn, fault_pitch, within = (ctl[8], ctl[9], ctl[10], ctl[11], ctl[12], ctl[13],
                                                                ctl[14], ctl[15], ctl[16])
    k_u = ctl[17]
    q = np.empty(2)
    for c in range(n):
        r = f[c]
        ri = iv[c]
        gp, gy, valid = inp[c, N_GP], inp[c, N_GY], inp[c, N_VALID] > 0.5
        # 1. estimate
        (r[F_PITCH], r[F_BIAS], r[F_P00], r[F_P01], r[F_P10], r[F_P11], ri[I_CNT_L], ri[I_CNT_R], ri[I_RAW_L],
         ri[I_RAW_R], r[F_X], r[F_V], r[F_A], r[F_YAW], ri[I_ENC_SEEN]) = estimate_car(
            est[0], est[1], est[2], est[3], est[4], est[5], est[6], est[7], est[8], est[9], r[F_PITCH], r[F_BIAS],
            r[F_P00], r[F_P01], r[F_P10], r[F_P11], ri[I_CNT_L], ri[I_CNT_R], ri[I_RAW_L], ri[I_RAW_R], r[F_X],
            r[F_V], r[F_A], r[F_YAW], r[F_X0], gp, gy, inp[c, N_AX], inp[c, N_AZ], enc[c, 0], enc[c, 1], ri[I_ENC_SEEN], valid,
            dt, inp[c, N_AGE])
        # 2. safety
        old_mode = ri[I_MODE]
        ri[I_MODE], ri[I_CAUSE], ri[I_MISSED] = safety_car(
            old_mode, ri[I_CAUSE], ri[I_MISSED], r[F_PITCH], valid, inp[c, N_BUS_OFF] > 0.5, inp[c, N_DRV] > 0.5,
            inp[c, N_ARM] > 0.5, inp[c, N_DISARM] > 0.5, fault_pitch, timeout)
        balancing = ri[I_MODE] == 1
        armed_now = balancing and old_mode != 1
        # 3. just armed: start observer, shaper and CSI at the estimate, at rest
        if armed_now:
            r[F_OBS_X], r[F_OBS_V] = r[F_X], r[F_V]
            r[F_SHP_X], r[F_SHP_V], r[F_SHP_A] = r[F_X], r[F_V], 0.0
            r[F_W0], r[F_W1], r[F_W2], r[F_W3] = ss[0] * r[F_V], ss[1] * r[F_V], 0.0, 0.0
            r[F_Q0], r[F_Q1] = pi0[0] * r[F_V], pi0[1] * r[F_V]
            r[F_XI] = 0.0
        # 4. distributed observer
        ref_w = inp[c, N_REF_W]
        deg = 0.0
        for j in range(nbw.shape[1]):
            deg += nbw[c, j]
        isolated = deg == 0.0 and ref_w == 0.0
        r[F_OBS_X], r[F_OBS_V] = observer_car(kind, gv[0], gv[1], gv[2], gv[3], gv[4], gv[5], gv[6], gv[7], gv[8],
                                              r[F_OBS_X], r[F_OBS_V], offsets[c], nbx[c], nbv[c], nboff[c], nbw[c],
                                              inp[c, N_REF_X], inp[c, N_REF_V], ref_w, dt)
        # 5. shaping
        r[F_SHP_X], r[F_SHP_V], r[F_SHP_A] = shape_car(r[F_SHP_X], r[F_SHP_V], r[F_SHP_A], r[F_OBS_X], r[F_OBS_V],
                                                       dt, vmax, amax, jmax, wn)
        # 6. CSI: forcing q = P_i1 G xi_d' + P_i0 G xi_d, filter, full desired state
        q[0] = pi1[0] * r[F_SHP_A] + pi0[0] * r[F_SHP_V]
        q[1] = pi1[1] * r[F_SHP_A] + pi0[1] * r[F_SHP_V]
        w = csi_car(Phi, G0, G1, r[F_W0:F_W3 + 1], r[F_Q0:F_Q1 + 1], q)
        r[F_W0], r[F_W1], r[F_W2], r[F_W3], r[F_Q0], r[F_Q1] = w[0], w[1], w[2], w[3], q[0], q[1]
        xd, vd, psid, psidotd = r[F_SHP_X], r[F_SHP_V], w[0], (b2 * r[F_SHP_V] - w[1]) / b1
        u_d = 0.0
        if ff > 0.5:
            psi_dd_d = -C1 * w[2] - C0 * w[0] - q[0]
            u_d = (psi_dd_d - a2 * psid) / b2
        # 7. tracking law, heading hold, saturation
        e0, e1, e2, e3 = xd - r[F_X], vd - r[F_V], psid - r[F_PITCH], psidotd - (gp - r[F_BIAS])
        u = u_d + K[0] * e0 + K[1] * e1 + K[2] * e2 + K[3] * e3 - k_i * r[F_XI] - k_u * r[F_UPREV]
        diff = -(hkp * r[F_YAW] + hkd * gy)
        left, right = 0.5 * (u - diff), 0.5 * (u + diff)
        tl, tr = min(max(left, -tmax), tmax), min(max(right, -tmax), tmax)
        sat = tl != left or tr != right
        if balancing and not sat and abs(e0) < within:   # conditional integration: trims friction only
            r[F_XI] = min(max(r[F_XI] + e0 * dt, -xi_lim), xi_lim)
        if not balancing:
            tl = tr = 0.0
            r[F_OBS_X], r[F_OBS_V] = r[F_X], 0.0   # arming starts from where the car is
        r[F_UPREV] = tl + tr
        oc = o[c]
        oc[O_TL], oc[O_TR] = tl, tr
        oc[O_ENABLE] = 1.0 if balancing else 0.0
        oc[O_SAT] = 1.0 if (sat and balancing) else 0.0
        oc[O_MODE], oc[O_CAUSE] = ri[I_MODE], ri[I_CAUSE]
        oc[O_XD], oc[O_VD], oc[O_PSID], oc[O_PSIDOTD], oc[O_UD] = xd, vd, psid, psidotd, u_d
        oc[O_EST_X], oc[O_EST_V], oc[O_EST_PITCH], oc[O_EST_YAW] = r[F_X], r[F_V], r[F_PITCH], r[F_YAW]
        oc[O_OBS_X], oc[O_OBS_V], oc[O_ETA1], oc[O_ETA2] = r[F_OBS_X], r[F_OBS_V], w[0], w[1]
        oc[O_ISOLATED] = 1.0 if isolated else 0.0
    return f, iv, o


def step(cfg: CoreConfig, s: CoreState, inp: CoreInputs, dt: float) -> tuple[CoreState, CoreOutputs]:
    """Advance N cars' control cores by one control period.

    Parameters
    ----------
    cfg : CoreConfig
    s : CoreState
    inp : CoreInputs
    dt : float
        Time since the previous step [s]: the control period, or a multiple of it after skipped
        cycles. The CSI is discretised for ``cfg.dt_s``; for another ``dt`` a configuration is made
        (pass one made for it, ``replace(cfg, dt_s=dt)``, to save that work every step).

    Returns
    -------
    (CoreState, CoreOutputs)
        New state and outputs; ``s`` is not modified.
    """
    nb = inp.neighbours
    fl = lambda a: np.ascontiguousarray(a, dtype=np.float64)  # noqa: E731
    return step_packed(cfg, s, inp.packed(), np.ascontiguousarray(inp.enc_counts, np.int64), fl(nb.x_m),
                       fl(nb.v_m_s), fl(nb.offset_m), fl(nb.weight), dt)


def step_packed(cfg: CoreConfig, s: CoreState, inp: np.ndarray, enc: np.ndarray, nb_x: np.ndarray,
                nb_v: np.ndarray, nb_off: np.ndarray, nb_w: np.ndarray, dt: float) -> tuple[CoreState, CoreOutputs]:
    """:func:`step` on already packed inputs (the firmware fills these arrays in place every cycle).

    Parameters
    ----------
    inp : ndarray
        (N, NIN) float64, columns ``N_*`` of this module.
    enc : ndarray
        (N, 2) int64 encoder counts.
    nb_x, nb_v, nb_off, nb_w : ndarray
        (N, M) float64 neighbour observer states, offsets and weights (see :class:`Neighbours`).
    """
    if dt != cfg.dt_s:
        cfg = replace(cfg, dt_s=float(dt))
    f, i, o = _kernel(*cfg.kernel, cfg.offsets_m, s.f, s.i, inp, enc, nb_x, nb_v, nb_off, nb_w, float(dt))
    return CoreState(f, i), CoreOutputs(o)


__all__ = ["CoreConfig", "CoreState", "CoreInputs", "CoreOutputs", "make_config", "init_state", "step", "step_packed",
           "Mode",
           "FaultCause", "Neighbours", "RefInput", "replace"]
