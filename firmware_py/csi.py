"""Causal steady-state inverse (paper eq. 5-7), including the P_i0 the paper omits.

For desired external signals xi_d = (x_d, x_dot_d) produced by an exosystem with
characteristic polynomial P(s) = s^2 + P1 s + P0 (ramps: P1 = P0 = 0), the filter

    eta_d'' + C1 eta_d' + C0 eta_d = -(P_i1 G xi_d' + P_i0 G xi_d)

converges to the bounded steady-state solution of eta' = D eta + G xi_d. For the
ramp exosystem, P_i1 = C1 D^-1 + C0 D^-2 and P_i0 = C0 D^-1.

The filter is discretised exactly for inputs that are linear between samples
(first-order hold), so a ramp input is reproduced without discretisation lag.
"""
from __future__ import annotations

from dataclasses import dataclass
from functools import lru_cache
from typing import Any

import numba
import numpy as np
import scipy.linalg


@dataclass(frozen=True)
class CsiDesign:
    """Coefficients of the CSI filter.

    Attributes
    ----------
    C1, C0 : float
        The stable filter polynomial s^2 + C1 s + C0 [1/s, 1/s^2].
    Pi1, Pi0 : ndarray
        (2, 2) coefficient matrices.
    G : ndarray
        (2, 2) internal-dynamics input matrix.
    D : ndarray
        (2, 2) internal-dynamics matrix.
    """

    C1: float
    C0: float
    Pi1: np.ndarray
    Pi0: np.ndarray
    G: np.ndarray
    D: np.ndarray


def design_csi(D: np.ndarray, G: np.ndarray, poles: tuple[float, float]) -> CsiDesign:
    """Compute the CSI coefficients for the ramp exosystem P(s) = s^2.

    Parameters
    ----------
    D, G : ndarray
        Internal dynamics (2, 2).
    poles : tuple of float
        Roots of s^2 + C1 s + C0 [1/s], both negative.

    Returns
    -------
    CsiDesign
        With P_i1 = C1 D^-1 + C0 D^-2 (eq. 6 with P1 = P0 = 0) and P_i0 = C0 D^-1, the remainder of
        (s^2 + C1 s + C0)(sI - D)^-1 modulo s^2, using (sI - D)^-1 = -D^-1 - s D^-2 - ...
    """
    p1, p2 = poles
    if p1 >= 0 or p2 >= 0:
        raise ValueError(f"CSI poles must be negative, got {poles}")
    C1, C0 = -(p1 + p2), p1 * p2
    Di = np.linalg.inv(D)
    return CsiDesign(C1, C0, C1 * Di + C0 * Di @ Di, C0 * Di, G, D)


@lru_cache(maxsize=32)
def foh_matrices(C1: float, C0: float, dt: float) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    """Exact first-order-hold discretisation of w' = F w + H q, w = (eta1, eta2, eta1', eta2')."""
    F = np.zeros((4, 4))
    F[0:2, 2:4] = np.eye(2)
    F[2:4, 0:2] = -C0 * np.eye(2)
    F[2:4, 2:4] = -C1 * np.eye(2)
    H = np.zeros((4, 2))
    H[2:4, :] = -np.eye(2)
    M = np.zeros((8, 8))
    M[0:4, 0:4], M[0:4, 4:6], M[4:6, 6:8] = F * dt, H * dt, np.eye(2)
    E = scipy.linalg.expm(M)
    return E[0:4, 0:4], E[0:4, 4:6], E[0:4, 6:8]


def write_params(p: Any, design: CsiDesign, dt_s: float) -> None:
    """Set a :data:`records.CONFIG` record's CSI fields for a control step of ``dt_s`` [s]."""
    Phi, G0, G1 = foh_matrices(design.C1, design.C0, float(dt_s))
    g = design.G[0, 1]
    p["C1"], p["C0"], p["csi_Phi"], p["csi_G0"], p["csi_G1"] = design.C1, design.C0, Phi, G0, G1
    p["csi_pi1"], p["csi_pi0"] = g * design.Pi1[:, 0], g * design.Pi0[:, 0]
    p["csi_rest"] = -(np.linalg.inv(design.D) @ design.G[:, 1])


@numba.njit(cache=True)
def csi_forcing(p: Any, v_d: float, a_d: float) -> tuple[float, float]:
    """Eq. 5's right-hand side q = P_i1 G xi_d' + P_i0 G xi_d for a desired speed v_d [m/s] and
    acceleration a_d [m/s^2] (G xi = (g v, 0): only the first column of each P_i matters)."""
    return p.csi_pi1[0] * a_d + p.csi_pi0[0] * v_d, p.csi_pi1[1] * a_d + p.csi_pi0[1] * v_d


@numba.njit(cache=True)
def _foh_row(p: Any, w: np.ndarray, q_prev: np.ndarray, q0: float, q1: float, r: int) -> float:
    """Row r of Phi w + G0 q_prev + G1 (q - q_prev), term by term (one car and N cars agree bit for bit)."""
    acc = 0.0
    for c in range(4):
        acc += p.csi_Phi[r, c] * w[c]
    acc += p.csi_G0[r, 0] * q_prev[0] + p.csi_G1[r, 0] * (q0 - q_prev[0])
    acc += p.csi_G0[r, 1] * q_prev[1] + p.csi_G1[r, 1] * (q1 - q_prev[1])
    return acc


@numba.njit(cache=True)
def csi_car(p: Any, s: Any) -> None:
    """One car's CSI step (eq. 5-7), in place on ``s.csi_w`` and ``s.csi_q`` (compiled; the core's step 6).

    The forcing (eq. 5's right-hand side) of the shaped ``s.shp_v_m_s``, ``s.shp_a_m_s2``, taken as
    linear from the last step's ``s.csi_q`` to it, advances the filter state w = (eta1, eta2, eta1',
    eta2') by the exact first-order-hold step of ``p`` (:func:`foh_matrices` at ``p.dt_s``).
    """
    w, q_prev = s.csi_w, s.csi_q
    q0, q1 = csi_forcing(p, s.shp_v_m_s, s.shp_a_m_s2)
    w0, w1 = _foh_row(p, w, q_prev, q0, q1, 0), _foh_row(p, w, q_prev, q0, q1, 1)
    w2, w3 = _foh_row(p, w, q_prev, q0, q1, 2), _foh_row(p, w, q_prev, q0, q1, 3)
    w[0], w[1], w[2], w[3] = w0, w1, w2, w3
    q_prev[0], q_prev[1] = q0, q1


@numba.njit(cache=True)
def csi_rest(p: Any, s: Any, v: float) -> None:
    """Start the filter at rest for a constant speed v [m/s]: eta = -D^-1 G xi, eta' = 0, and the
    forcing of that speed at no acceleration."""
    w = s.csi_w
    w[0], w[1], w[2], w[3] = p.csi_rest[0] * v, p.csi_rest[1] * v, 0.0, 0.0
    s.csi_q[0], s.csi_q[1] = csi_forcing(p, v, 0.0)


@numba.njit(cache=True)
def desired_state(p: Any, s: Any) -> tuple[float, float, float, float]:
    """Eq. 3: the full desired state X_d = (x_d [m], v_d [m/s], psi_d [rad], psi_dot_d [rad/s]) from the
    shaped (x_d, v_d) and the CSI's eta_d: psi_d = eta_d1, psi_dot_d = (b2 v_d - eta_d2) / b1."""
    v_d, w = s.shp_v_m_s, s.csi_w
    return s.shp_x_m, v_d, w[0], (p.b2 * v_d - w[1]) / p.b1
