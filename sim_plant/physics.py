"""Nonlinear planar two-wheeled inverted pendulum with yaw, stepped by fixed-step RK4.

Per car the state is (x, v, psi, psi_dot, yaw, yaw_rate, tau_l, tau_r):
axle position [m], speed [m/s], pitch [rad], pitch rate [rad/s], heading [rad],
yaw rate [rad/s] and the two motors' actual torques [N m] (first-order current
lag towards the clipped command). With a = M + 2 m_w + 2 I_w / r^2, b = M l,
c = I_b + M l^2, d = M g l and tau = tau_l + tau_r minus viscous friction:

    [a        b cos psi] [x_ddot  ]   [b sin psi psi_dot^2 + tau / r]
    [b cos psi    c    ] [psi_ddot] = [d sin psi - tau              ]

    J_yaw yaw_ddot = (W / 2 r)(tau_r - tau_l),  J_yaw = I_z + 2 (m_w + I_w / r^2)(W / 2)^2

The motor torques are advanced with the exact solution of their lag (the target is constant over a
step), and RK4 sees the torque at each stage's time. A car whose |psi| passes ``fall_pitch_rad``
has fallen: it lies at +/- pi/2 and stays.
The kernels are compiled with numba; they loop over cars and substeps.
"""
from __future__ import annotations

import math
from typing import Sequence

import numba
import numpy as np

from sim_plant.params import CarTruth

NSTATE = 8
# index of each parameter in a car's packed float64 row, as the kernels take it
P_A, P_B, P_C, P_D, P_R, P_JYAW, P_W, P_TMAX, P_TLAG, P_FRIC, P_GL, P_GR, P_FALL, P_H, P_G, P_CPRAD = range(16)


def pack_fleet(cars: Sequence[CarTruth]) -> np.ndarray:
    """The kernels' (N, P) parameter rows, one :func:`pack_params` row per car."""
    return np.ascontiguousarray(np.stack([pack_params(c) for c in cars]))


def pack_params(p: CarTruth) -> np.ndarray:
    """One car's parameter row of the kernels, from :class:`CarTruth`."""
    r = p.wheel_radius_m
    a = p.body_mass_kg + 2 * p.wheel_mass_kg + 2 * p.wheel_inertia_kg_m2 / r**2
    b = p.body_mass_kg * p.com_height_m
    c = p.body_inertia_kg_m2 + p.body_mass_kg * p.com_height_m**2
    d = p.body_mass_kg * p.gravity_m_s2 * p.com_height_m
    jyaw = p.yaw_inertia_kg_m2 + 2 * (p.wheel_mass_kg + p.wheel_inertia_kg_m2 / r**2) * (p.track_width_m / 2) ** 2
    return np.array([a, b, c, d, r, jyaw, p.track_width_m, p.torque_max_nm, p.current_lag_s, p.friction_nm_s_rad,
                     1.0, 1.0 + p.gain_mismatch, p.fall_pitch_rad, p.imu_height_m, p.gravity_m_s2,
                     p.counts_per_rev / (2.0 * math.pi)])


@numba.njit(cache=True, inline="always")
def _accels(s: np.ndarray, pp: np.ndarray) -> tuple[float, float, float]:
    a, b, c, d, r = pp[P_A], pp[P_B], pp[P_C], pp[P_D], pp[P_R]
    v, psi, dpsi = s[1], s[2], s[3]
    tau = s[6] + s[7] - 2.0 * pp[P_FRIC] * (v / r - dpsi)
    cp, sp = math.cos(psi), math.sin(psi)
    m11, m12, m22 = a, b * cp, c
    f1 = b * sp * dpsi * dpsi + tau / r
    f2 = d * sp - tau
    det = m11 * m22 - m12 * m12
    xdd = (m22 * f1 - m12 * f2) / det
    pdd = (m11 * f2 - m12 * f1) / det
    ydd = (pp[P_W] / (2.0 * r)) * (s[7] - s[6]) / pp[P_JYAW]
    return xdd, pdd, ydd


@numba.njit(cache=True)
def _deriv(s: np.ndarray, tgt_l: float, tgt_r: float, pp: np.ndarray, out: np.ndarray) -> None:
    xdd, pdd, ydd = _accels(s, pp)
    out[0] = s[1]
    out[1] = xdd
    out[2] = s[3]
    out[3] = pdd
    out[4] = s[5]
    out[5] = ydd
    out[6] = (tgt_l - s[6]) / pp[P_TLAG]
    out[7] = (tgt_r - s[7]) / pp[P_TLAG]


@numba.njit(cache=True)
def rk4_advance(state: np.ndarray, fallen: np.ndarray, cmd_l: np.ndarray, cmd_r: np.ndarray, pp: np.ndarray,
                dt: float, nsub: int) -> None:
    """Advance every car in place by ``nsub`` RK4 steps of ``dt`` with the commands held.

    Parameters
    ----------
    state : ndarray
        (N, 8) float64, updated in place.
    fallen : ndarray
        (N,) bool, updated in place.
    cmd_l, cmd_r : ndarray
        Commanded wheel torques (N,) [N m] (already zero for a disabled driver).
    pp : ndarray
        (N, P) parameter rows (:func:`pack_fleet`).
    dt : float
        Plant step [s].
    nsub : int
        Number of steps.
    """
    n = state.shape[0]
    k1 = np.empty(NSTATE)
    k2 = np.empty(NSTATE)
    k3 = np.empty(NSTATE)
    k4 = np.empty(NSTATE)
    tmp = np.empty(NSTATE)
    for i in range(n):
        if fallen[i]:
            continue
        p = pp[i]
        tmax = p[P_TMAX]
        tl = min(max(cmd_l[i] * p[P_GL], -tmax), tmax)
        tr = min(max(cmd_r[i] * p[P_GR], -tmax), tmax)
        s = state[i]
        lag = p[P_TLAG]
        e_half, e_full = math.exp(-0.5 * dt / lag), math.exp(-dt / lag)
        for _ in range(nsub):
            # the motor torques follow their first-order lag exactly (constant target over the step);
            # RK4 integrates the mechanics with the torque at each stage's time
            l0, r0 = s[6], s[7]
            lh, rh = tl + (l0 - tl) * e_half, tr + (r0 - tr) * e_half
            l1, r1 = tl + (l0 - tl) * e_full, tr + (r0 - tr) * e_full
            _deriv(s, tl, tr, p, k1)
            for j in range(6):
                tmp[j] = s[j] + 0.5 * dt * k1[j]
            tmp[6], tmp[7] = lh, rh
            _deriv(tmp, tl, tr, p, k2)
            for j in range(6):
                tmp[j] = s[j] + 0.5 * dt * k2[j]
            _deriv(tmp, tl, tr, p, k3)
            for j in range(6):
                tmp[j] = s[j] + dt * k3[j]
            tmp[6], tmp[7] = l1, r1
            _deriv(tmp, tl, tr, p, k4)
            for j in range(6):
                s[j] += dt / 6.0 * (k1[j] + 2.0 * k2[j] + 2.0 * k3[j] + k4[j])
            s[6], s[7] = l1, r1
            if abs(s[2]) > p[P_FALL]:
                fallen[i] = True
                s[2] = math.copysign(0.5 * math.pi, s[2])
                s[1] = 0.0
                s[3] = 0.0
                s[5] = 0.0
                s[6] = 0.0
                s[7] = 0.0
                break


@numba.njit(cache=True)
def specific_force(state: np.ndarray, fallen: np.ndarray, pp: np.ndarray, out: np.ndarray) -> None:
    """Body-frame accelerometer reading (a_x, a_z) [m/s^2] of every car, noise-free, into out (N, 2)."""
    for i in range(state.shape[0]):
        s = state[i]
        h, g = pp[i, P_H], pp[i, P_G]
        psi, dpsi = s[2], s[3]
        if fallen[i]:
            xdd, pdd = 0.0, 0.0
        else:
            xdd, pdd, _ = _accels(s, pp[i])
        cp, sp = math.cos(psi), math.sin(psi)
        px = xdd + h * (pdd * cp - dpsi * dpsi * sp)
        pz = -h * (pdd * sp + dpsi * dpsi * cp)
        fx, fz = px, pz + g
        out[i, 0] = fx * cp - fz * sp
        out[i, 1] = fx * sp + fz * cp


@numba.njit(cache=True)
def sample_sensors(state: np.ndarray, fallen: np.ndarray, pp: np.ndarray, x0_m: np.ndarray, bias: np.ndarray,
                   noise: np.ndarray, imu_out: np.ndarray, enc_out: np.ndarray) -> None:
    """Every car's IMU and encoder reading now, before the CAN quantisation.

    Parameters
    ----------
    state, fallen, pp
        As for :func:`rk4_advance`.
    x0_m : ndarray
        (N,) start positions [m] (the encoders count from there).
    bias : ndarray
        (N, 2) gyro biases (pitch, yaw) [rad/s].
    noise : ndarray
        (N, 4) noise already scaled: gyro pitch, gyro yaw [rad/s], accel x, accel z [m/s^2].
    imu_out : ndarray
        (4, N) out, a row each (contiguous): gyro pitch, gyro yaw [rad/s], accel x, accel z [m/s^2].
    enc_out : ndarray
        (N, 2) int64 out: left, right counts, floor of the wheel angle relative to the body.
    """
    f = np.empty((state.shape[0], 2))
    specific_force(state, fallen, pp, f)
    for i in range(state.shape[0]):
        s = state[i]
        r, half_track_m, counts_per_rad = pp[i, P_R], 0.5 * pp[i, P_W], pp[i, P_CPRAD]
        imu_out[0, i] = s[3] + bias[i, 0] + noise[i, 0]
        imu_out[1, i] = s[5] + bias[i, 1] + noise[i, 1]
        imu_out[2, i] = f[i, 0] + noise[i, 2]
        imu_out[3, i] = f[i, 1] + noise[i, 3]
        phi_l = (s[0] - x0_m[i] - half_track_m * s[4]) / r - s[2]
        phi_r = (s[0] - x0_m[i] + half_track_m * s[4]) / r - s[2]
        enc_out[i, 0] = int(math.floor(phi_l * counts_per_rad))
        enc_out[i, 1] = int(math.floor(phi_r * counts_per_rad))

