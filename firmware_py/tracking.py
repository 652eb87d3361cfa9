"""Tracking law u = u_d + K (X_d - X) (paper eq. 10), heading hold and torque saturation.

The gains are designed here with scipy (numpy, at configuration time); the law itself is compiled
and runs once per car per step in the core (step 7).
"""
from __future__ import annotations

from typing import Any

import numba
import numpy as np
import scipy.linalg


def discretise(A: np.ndarray, B: np.ndarray, dt: float) -> tuple[np.ndarray, np.ndarray]:
    """Zero-order-hold discretisation (Ad, Bd) of X' = A X + B u at period dt [s]."""
    n, m = B.shape
    M = np.zeros((n + m, n + m))
    M[:n, :n], M[:n, n:] = A * dt, B * dt
    E = scipy.linalg.expm(M)
    return E[:n, :n], E[:n, n:]


def lqr_gain(A: np.ndarray, B: np.ndarray, q: tuple[float, ...], r: float, dt: float | None = None) -> np.ndarray:
    """LQR gain, discrete-time at the control period when ``dt`` is given (the default in the core).

    A continuous-time design for this light car puts a closed-loop pitch pole at several hundred rad/s,
    beyond what a 200 Hz loop with a 2 ms motor lag can realise; the discrete design at the
    control period accounts for the sampling and stays realisable.

    Parameters
    ----------
    A, B : ndarray
        (n, n), (n, 1) continuous-time model.
    q : tuple of float
        Diagonal of Q, weights of (x [1/m^2], x_dot [s^2/m^2], psi [1/rad^2], psi_dot [s^2/rad^2], ...).
    r : float
        Weight of u [1/(N m)^2].
    dt : float, optional
        Control period [s]; None gives the continuous-time design.

    Returns
    -------
    ndarray
        K, shape (n,), so that u = K (X_d - X) minimises the quadratic cost.
    """
    Q = np.diag(q)
    R = np.array([[r]])
    if dt is None:
        P = scipy.linalg.solve_continuous_are(A, B, Q, R)
        return (np.linalg.solve(R, B.T @ P)).ravel()
    Ad, Bd = discretise(A, B, dt)
    Qd, Rd = Q * dt, R * dt
    P = scipy.linalg.solve_discrete_are(Ad, Bd, Qd, Rd)
    return np.linalg.solve(Rd + Bd.T @ P @ Bd, Bd.T @ P @ Ad).ravel()


def lqi_gain(A: np.ndarray, B: np.ndarray, q: tuple[float, ...], q_int: float, r: float,
             dt: float | None = None) -> tuple[np.ndarray, float]:
    """LQR on the model augmented with the integral of the position error (LQI).

    The augmented state is (X - X_d, xi) with xi' = x_d - x [m s]. Integral action removes the
    steady lag that wheel friction (absent from the linear model) causes at constant speed.

    Returns
    -------
    (ndarray, float)
        K (4,) and K_i [N m/(m s)]: u = u_d + K (X_d - X) - K_i xi.
    """
    Aa = np.zeros((5, 5))
    Aa[:4, :4] = A
    Aa[4, 0] = -1.0
    Ba = np.vstack([B, [[0.0]]])
    Ka = lqr_gain(Aa, Ba, (*q, q_int), r, dt)
    return Ka[:4], float(Ka[4])


def delayed_lqi_gain(A: np.ndarray, B: np.ndarray, q: tuple[float, ...], q_int: float, r: float, dt: float
                     ) -> tuple[np.ndarray, float, float]:
    """Discrete LQR for the real loop: the command computed from sample k acts from sample k+1 on.

    A firmware samples its sensors, computes and sends; the motor driver applies the command at the
    next control period. That one-sample delay is part of the design model: the state is augmented
    with the previous command, z = (X - X_d, xi, u_prev), and the gain on u_prev compensates the delay.
    With ``q_int = 0`` there is no integral state (k_i = 0).

    Returns
    -------
    (ndarray, float, float)
        K (4,), k_i [N m/(m s)] and k_u [-]: u = u_d + K (X_d - X) - k_i xi - k_u u_prev.
    """
    n = A.shape[0]
    if q_int > 0:
        Ac = np.zeros((n + 1, n + 1))
        Ac[:n, :n] = A
        Ac[n, 0] = -1.0
        Bc = np.vstack([B, [[0.0]]])
        qa = (*q, q_int)
    else:
        Ac, Bc, qa = A, B, tuple(q)
    Ad, Bd = discretise(Ac, Bc, dt)
    m = Ad.shape[0]
    Az = np.zeros((m + 1, m + 1))
    Az[:m, :m], Az[:m, m:] = Ad, Bd
    Bz = np.zeros((m + 1, 1))
    Bz[m, 0] = 1.0
    Qz = np.diag((*qa, 0.0)) * dt
    Rz = np.array([[r]]) * dt
    P = scipy.linalg.solve_discrete_are(Az, Bz, Qz, Rz)
    Kz = np.linalg.solve(Rz + Bz.T @ P @ Bz, Bz.T @ P @ Az).ravel()
    return Kz[:n], (float(Kz[n]) if q_int > 0 else 0.0), float(Kz[m])


def delayed_closed_loop_eigenvalues(A: np.ndarray, B: np.ndarray, K: np.ndarray, k_i: float, k_u: float,
                                    dt: float) -> np.ndarray:
    """Eigenvalues (z-plane) of the sampled loop with one sample of command delay."""
    n = A.shape[0]
    Ac = np.zeros((n + 1, n + 1))
    Ac[:n, :n] = A
    Ac[n, 0] = -1.0
    Bc = np.vstack([B, [[0.0]]])
    Ad, Bd = discretise(Ac, Bc, dt)
    m = n + 1
    Az = np.zeros((m + 1, m + 1))
    Az[:m, :m], Az[:m, m:] = Ad, Bd
    Kz = np.concatenate([K, [k_i, k_u]])
    Bz = np.zeros((m + 1, 1))
    Bz[m, 0] = 1.0
    return np.linalg.eigvals(Az - Bz @ Kz.reshape(1, -1))


def placement_gain(A: np.ndarray, B: np.ndarray, poles: tuple[float, ...]) -> np.ndarray:
    """Pole-placement gain K (4,) with eig(A - B K) = poles [1/s]."""
    import scipy.signal  # only here: importing it costs half a second at every process start

    return scipy.signal.place_poles(A, B, np.asarray(poles, dtype=float)).gain_matrix.ravel()


def delayed_placement_gain(A: np.ndarray, B: np.ndarray, poles: tuple[float, ...], dt: float,
                           delay_pole_z: float = 0.1) -> tuple[np.ndarray, float]:
    """Pole placement for the real sampled loop with its one-sample command delay.

    The continuous ``poles`` [1/s] are mapped to z = exp(p dt) and placed on the ZOH model augmented
    with the previous command; the extra (delay) pole goes to ``delay_pole_z``.

    Returns
    -------
    (ndarray, float)
        K (4,) and k_u: u = u_d + K (X_d - X) - k_u u_prev.
    """
    import scipy.signal  # only here: importing it costs half a second at every process start

    n = A.shape[0]
    Ad, Bd = discretise(A, B, dt)
    Az = np.zeros((n + 1, n + 1))
    Az[:n, :n], Az[:n, n:] = Ad, Bd
    Bz = np.zeros((n + 1, 1))
    Bz[n, 0] = 1.0
    z = np.concatenate([np.exp(np.asarray(poles, dtype=float) * dt), [delay_pole_z]])
    Kz = scipy.signal.place_poles(Az, Bz, z).gain_matrix.ravel()
    return Kz[:n], float(Kz[n])


def closed_loop_eigenvalues(A: np.ndarray, B: np.ndarray, K: np.ndarray) -> np.ndarray:
    """Eigenvalues of A - B K [1/s]."""
    return np.linalg.eigvals(A - B @ K.reshape(1, -1))


@numba.njit(cache=True)
def feedforward_torque(p: Any, s: Any) -> float:
    """u_d = (psi_d'' - a2 psi_d) / b2 [N m], the pitch channel's model inverse, with psi_d'' from the CSI
    filter itself (eq. 5 solved for eta_d1''); 0 unless ``p.feedforward`` (the paper's choice)."""
    if not p.feedforward:
        return 0.0
    w = s.csi_w
    psi_dd_d = -p.C1 * w[2] - p.C0 * w[0] - s.csi_q[0]
    return (psi_dd_d - p.a2 * w[0]) / p.b2


@numba.njit(cache=True)
def tracking_law(p: Any, s: Any, m: Any, X_d: tuple, u_d: float) -> tuple[float, float]:
    """Eq. 10 with the loop's integral and delay terms: u = u_d + K (X_d - X) - k_i xi - k_u u_prev.

    X = (x, v, psi, psi_dot) is the estimate, psi_dot the pitch gyro less its estimated bias. The sum is
    written out term by term, so one car and N cars give bit-identical results.

    Returns
    -------
    (float, float)
        Total wheel torque u [N m] and the position error x_d - x [m].
    """
    x_d, v_d, psi_d, psi_dot_d = X_d
    e0, e1, e2 = x_d - s.x_m, v_d - s.v_m_s, psi_d - s.pitch_rad
    e3 = psi_dot_d - (m.gyro_pitch_rad_s - s.gyro_bias_rad_s)
    K = p.K
    return u_d + K[0] * e0 + K[1] * e1 + K[2] * e2 + K[3] * e3 - p.k_i * s.xi_m_s - p.k_u * s.u_prev_nm, e0


@numba.njit(cache=True)
def heading_hold(p: Any, s: Any, m: Any) -> float:
    """Differential torque tau_R - tau_L [N m] that holds the heading (and damps the yaw rate)."""
    return -(p.heading_kp_nm_rad * s.yaw_rad + p.heading_kd_nm_s_rad * m.gyro_yaw_rad_s)


@numba.njit(cache=True)
def split_and_saturate(p: Any, u: float, diff: float) -> tuple[float, float, bool]:
    """Wheel torques (left, right) [N m] from total u and differential diff, each clipped to
    +-``p.torque_max_nm``, and whether either was clipped."""
    tmax = p.torque_max_nm
    left, right = 0.5 * (u - diff), 0.5 * (u + diff)
    tl, tr = min(max(left, -tmax), tmax), min(max(right, -tmax), tmax)
    return tl, tr, tl != left or tr != right


@numba.njit(cache=True)
def integrate_error(p: Any, s: Any, e_x: float) -> None:
    """xi' = x_d - x, by forward Euler, clamped to +-``p.integral_limit_m_s``. The caller integrates
    conditionally: only while balancing, unsaturated and within ``p.integrate_within_m`` (it trims
    friction, it must not wind up)."""
    lim = p.integral_limit_m_s
    s.xi_m_s = min(max(s.xi_m_s + e_x * p.dt_s, -lim), lim)
