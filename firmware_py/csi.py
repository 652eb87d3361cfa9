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


def csi_forcing(design: CsiDesign, v_d: np.ndarray, a_d: np.ndarray) -> np.ndarray:
    """The right-hand side q = P_i1 G xi_d' + P_i0 G xi_d for N cars.

    Parameters
    ----------
    v_d : ndarray
        Desired speeds, shape (N,) [m/s]. (G picks the speed component of xi_d.)
    a_d : ndarray
        Desired accelerations, shape (N,) [m/s^2].

    Returns
    -------
    ndarray
        Shape (N, 2).
    """
    g = design.G[0, 1]
    # G xi = (g v, 0); G xi' = (g a, 0): only the first column of P_i matters.
    return (g * a_d)[:, None] * design.Pi1[:, 0][None, :] + (g * v_d)[:, None] * design.Pi0[:, 0][None, :]


def csi_step(design: CsiDesign, w: np.ndarray, q_prev: np.ndarray, q: np.ndarray, dt: float) -> np.ndarray:
    """Advance the filter by dt with the forcing linear from q_prev to q.

    Parameters
    ----------
    w : ndarray
        Filter state (N, 4): (eta1, eta2, eta1', eta2').
    q_prev, q : ndarray
        Forcing at the start and end of the step, (N, 2).
    dt : float
        Step [s].

    Returns
    -------
    ndarray
        New state (N, 4).
    """
    Phi, G0, G1 = foh_matrices(design.C1, design.C0, float(dt))
    w = np.ascontiguousarray(w, dtype=np.float64)
    out = np.empty_like(w)
    for i in range(w.shape[0]):
        out[i] = csi_car(Phi, G0, G1, w[i], np.ascontiguousarray(q_prev[i], np.float64),
                         np.ascontiguousarray(q[i], np.float64))
    return out


@numba.njit(cache=True)
def csi_car(Phi: np.ndarray, G0: np.ndarray, G1: np.ndarray, w: np.ndarray, q_prev: np.ndarray, q: np.ndarray
            ) -> np.ndarray:
    """One car's filter step (compiled): Phi w + G0 q_prev + G1 (q - q_prev), written out term by term."""
    out = np.empty(4)
    for r in range(4):
        acc = 0.0
        for c in range(4):
            acc += Phi[r, c] * w[c]
        for c in range(2):
            acc += G0[r, c] * q_prev[c] + G1[r, c] * (q[c] - q_prev[c])
        out[r] = acc
    return out


def csi_steady_state(design: CsiDesign, v_d: np.ndarray) -> np.ndarray:
    """The filter state at rest for constant speed: eta = -D^-1 G xi (N, 4)."""
    eta = -(v_d[:, None] * design.G[:, 1][None, :]) @ np.linalg.inv(design.D).T
    return np.concatenate([eta, np.zeros_like(eta)], axis=1)


def desired_state(b1: float, b2: float, x_d: np.ndarray, v_d: np.ndarray, w: np.ndarray) -> np.ndarray:
    """Full desired state X_d = (x_d, v_d, psi_d, psi_dot_d), (N, 4), from eq. 3."""
    psi_d = w[:, 0]
    psi_dot_d = (b2 * v_d - w[:, 1]) / b1
    return np.stack([x_d, v_d, psi_d, psi_dot_d], axis=1)
