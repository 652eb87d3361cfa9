"""The four distributed observers (paper eq. 11-14), vectorised over N cars.

Each car i keeps z_i = (x_hat_i, v_hat_i), its *desired* position [m] and speed
[m/s]. Neighbours enter through padded arrays of shape (N, M): their last
beaconed observer state and offset, and a weight w_ij (a_ij times "fresh").
Offsets: x_i -> x_r + Delta_i, so the consensus term is
(x_hat_j - x_hat_i + Delta_i - Delta_j), zero at the formation.

A car that hears no fresh neighbour and no reference brings its desired speed
to zero at ``stop_decel_m_s2`` (a controlled stop) instead of holding a stale speed.
"""
from __future__ import annotations

from dataclasses import dataclass

import numpy as np

KINDS = ("position_sync", "speed_sync", "first_order", "second_order")


@dataclass(frozen=True)
class ObserverGains:
    """Gains, named as in the paper (see :class:`tools.scenario.Gains`)."""

    k: float = 1.0
    k_bx: float = 1.0
    k_bv: float = 1.0
    k_b: float = 1.0
    gamma: float = 1.0
    k_B: float = 1.0
    k_BX: float = 1.0
    k_BV: float = 1.0
    stop_decel_m_s2: float = 0.5


@dataclass(frozen=True)
class Neighbours:
    """What each car heard: padded (N, M) arrays; M may be 0.

    Attributes
    ----------
    x_m, v_m_s : ndarray
        Neighbours' beaconed observer state.
    offset_m : ndarray
        Neighbours' formation offsets Delta_j.
    weight : ndarray
        a_ij for fresh neighbours, 0 for stale or padding.
    """

    x_m: np.ndarray
    v_m_s: np.ndarray
    offset_m: np.ndarray
    weight: np.ndarray

    @staticmethod
    def none(n: int) -> "Neighbours":
        z = np.zeros((n, 0))
        return Neighbours(z, z, z, z)


@dataclass(frozen=True)
class RefInput:
    """The remote-control reference as each car sees it, (N,) arrays.

    Attributes
    ----------
    x_m, v_m_s : ndarray
        Reference position and speed.
    weight : ndarray
        1 where the car hears a fresh reference, else 0.
    """

    x_m: np.ndarray
    v_m_s: np.ndarray
    weight: np.ndarray


def observer_step(kind: str, g: ObserverGains, x: np.ndarray, v: np.ndarray, offset_m: np.ndarray,
                  nb: Neighbours, ref: RefInput, dt: float) -> tuple[np.ndarray, np.ndarray]:
    """Advance every car's observer by dt.

    Parameters
    ----------
    kind : str
        One of :data:`KINDS`.
    g : ObserverGains
    x, v : ndarray
        Observer state (N,) [m, m/s].
    offset_m : ndarray
        Own offsets Delta_i (N,) [m].
    nb : Neighbours
    ref : RefInput
    dt : float
        Step [s].

    Returns
    -------
    (ndarray, ndarray)
        New (x_hat, v_hat), each (N,).
    """
    w = nb.weight
    deg = w.sum(axis=1)
    # sum_j a_ij (x_j - x_i + Delta_i - Delta_j)
    pos_err = (w * (nb.x_m - nb.offset_m)).sum(axis=1) - deg * (x - offset_m)
    ref_pos_err = ref.x_m + offset_m - x
    hr = ref.weight
    if kind == "first_order":
        v_new = (g.k * pos_err + g.k_bx * hr * ref_pos_err + g.k_bv * hr * ref.v_m_s) / (1.0 + g.k_bv * hr)
    elif kind == "second_order":
        vel_err = (w * nb.v_m_s).sum(axis=1) - deg * v
        acc = g.k * (pos_err + g.gamma * vel_err) + g.k_b * hr * (ref_pos_err + g.gamma * (ref.v_m_s - v))
        v_new = v + acc * dt
    elif kind == "position_sync":
        v_new = g.k_B * pos_err
    elif kind == "speed_sync":
        vel_sum = (w * nb.v_m_s).sum(axis=1)
        v_new = (g.k_BX * pos_err + g.k_BV * vel_sum) / (1.0 + g.k_BV * deg)
    else:
        raise ValueError(f"unknown observer {kind!r}; expected one of {KINDS}")
    if kind in ("position_sync", "speed_sync"):
        # the leader (the car that hears the reference) tracks it exactly: x_Ar = x_0, v_Ar = v_0
        leader = hr > 0
        x_new = np.where(leader, ref.x_m + offset_m, x + v_new * dt)
        v_new = np.where(leader, ref.v_m_s, v_new)
    else:
        x_new = x + v_new * dt
    isolated = (deg == 0) & (hr == 0)
    if np.any(isolated):
        v_stop = v - np.clip(v, -g.stop_decel_m_s2 * dt, g.stop_decel_m_s2 * dt)
        v_new = np.where(isolated, v_stop, v_new)
        x_new = np.where(isolated, x + v_stop * dt, x_new)
    return x_new, v_new


def observer_equilibrium_residual(kind: str, g: ObserverGains, offset_m: np.ndarray, adjacency: np.ndarray,
                                  hears_ref: np.ndarray, x_r: float, v_r: float) -> np.ndarray:
    """Time derivative residual of every observer at the formation (x_hat_i = x_r + Delta_i, v_hat_i = v_r).

    At the formation, a correct observer moves exactly with the reference: returns v_hat_new - v_r
    for a dense adjacency (N, N). Used by tests to show each observer's equilibrium is the formation.
    """
    n = len(offset_m)
    x = x_r + offset_m
    v = np.full(n, v_r)
    nb = Neighbours(np.broadcast_to(x, (n, n)).copy(), np.broadcast_to(v, (n, n)).copy(),
                    np.broadcast_to(offset_m, (n, n)).copy(), adjacency.astype(float))
    ref = RefInput(np.full(n, x_r), np.full(n, v_r), hears_ref.astype(float))
    _, v_new = observer_step(kind, g, x, v, offset_m, nb, ref, 1e-3)
    return v_new - v_r
