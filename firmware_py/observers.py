"""The four distributed observers (paper eq. 11-14), one car at a time (the core's step 4).

Each car i keeps z_i = (x_hat_i, v_hat_i), its *desired* position [m] and speed
[m/s]. Neighbours enter through padded arrays of shape (N, M): their last
beaconed observer state and offset, and a weight w_ij (a_ij times "fresh").
Offsets: x_i -> x_r + Delta_i, so the consensus term is
(x_hat_j - x_hat_i + Delta_i - Delta_j), zero at the formation.

A car that hears no fresh neighbour and no reference brings its desired speed
to zero at ``stop_decel_m_s2`` (a controlled stop) instead of holding a stale speed.
"""
from __future__ import annotations

from dataclasses import dataclass, fields
from enum import IntEnum
from typing import Any

import numba
import numpy as np

from firmware_py.records import CONFIG, INPUT, STATE


class Observer(IntEnum):
    """The four observers (the config's ``observer`` field; compiled code compares with these)."""

    POSITION_SYNC = 0   # eq. 11
    SPEED_SYNC = 1      # eq. 12
    FIRST_ORDER = 2     # eq. 13
    SECOND_ORDER = 3    # eq. 14

    @classmethod
    def named(cls, name: str) -> "Observer":
        """The observer of a scenario's ``observer`` name (e.g. ``"first_order"``)."""
        if name.upper() not in cls.__members__:
            raise ValueError(f"unknown observer {name!r}; expected one of {KINDS}")
        return cls[name.upper()]


KINDS = tuple(o.name.lower() for o in Observer)


@dataclass(frozen=True)
class ObserverGains:
    """Gains, named as in the paper (see :class:`base.config.Gains`).

    The core's own copy, so that it imports nothing of the config layer; build it from any
    object with these attribute names with :meth:`from_attrs`.
    """

    k: float = 1.0
    k_bx: float = 1.0
    k_bv: float = 1.0
    k_b: float = 1.0
    gamma: float = 1.0
    k_B: float = 1.0
    k_BX: float = 1.0
    k_BV: float = 1.0
    stop_decel_m_s2: float = 0.5

    @classmethod
    def from_attrs(cls, src: object, **overrides: float) -> "ObserverGains":
        """The gains ``src`` has by these names (e.g. a scenario's ``gains``), then ``overrides``."""
        vals = {f.name: float(getattr(src, f.name)) for f in fields(cls) if hasattr(src, f.name)}
        return cls(**{**vals, **overrides})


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


@numba.njit(cache=True)
def observer_car(p: Any, s: Any, m: Any, offset_m: float, nb: tuple) -> bool:
    """One car's observer step, in place on ``s.obs_x_m``, ``s.obs_v_m_s`` (compiled; the core's step 4).

    Parameters
    ----------
    p : records.CONFIG record
        ``observer`` (an :class:`Observer`) and its gains.
    s : records.STATE record
        The car's observer state z_i = (x_hat_i [m], v_hat_i [m/s]).
    m : records.INPUT record
        The reference as heard: ``ref_x_m`` [m], ``ref_v_m_s`` [m/s], ``ref_weight`` (1 fresh, 0 none).
    offset_m : float
        Own offset Delta_i [m].
    nb : tuple of ndarray
        (x_hat_j [m], v_hat_j [m/s], Delta_j [m], a_ij) of the car's neighbours, each (M,); a_ij is 0 for
        a stale neighbour or padding.

    Returns
    -------
    bool
        True when the car heard no one (no fresh neighbour, no reference): it stops at ``stop_decel_m_s2``.
    """
    nb_x, nb_v, nb_off, nb_w = nb
    x, v, dt = s.obs_x_m, s.obs_v_m_s, p.dt_s
    ref_x, ref_v, ref_w = m.ref_x_m, m.ref_v_m_s, m.ref_weight
    deg = 0.0
    pos_sum = 0.0
    vel_sum = 0.0
    for j in range(nb_w.shape[0]):
        deg += nb_w[j]
        pos_sum += nb_w[j] * (nb_x[j] - nb_off[j])
        vel_sum += nb_w[j] * nb_v[j]
    # sum_j a_ij (x_j - x_i + Delta_i - Delta_j)
    pos_err = pos_sum - deg * (x - offset_m)
    ref_pos_err = ref_x + offset_m - x
    if deg == 0.0 and ref_w == 0.0:
        # hears no one: a controlled stop, never a stale speed
        dv = min(max(v, -p.stop_decel_m_s2 * dt), p.stop_decel_m_s2 * dt)
        v_stop = v - dv
        s.obs_x_m, s.obs_v_m_s = x + v_stop * dt, v_stop
        return True
    kind = p.observer
    if kind == Observer.FIRST_ORDER:     # eq. 13, solved for v_hat (it is implicit)
        v_new = (p.k * pos_err + p.k_bx * ref_w * ref_pos_err + p.k_bv * ref_w * ref_v) / (1.0 + p.k_bv * ref_w)
    elif kind == Observer.SECOND_ORDER:  # eq. 14
        vel_err = vel_sum - deg * v
        acc = p.k * (pos_err + p.gamma * vel_err) + p.k_b * ref_w * (ref_pos_err + p.gamma * (ref_v - v))
        v_new = v + acc * dt
    elif kind == Observer.POSITION_SYNC:  # eq. 11
        v_new = p.k_B * pos_err
    else:                                 # eq. 12, solved for v_hat
        v_new = (p.k_BX * pos_err + p.k_BV * vel_sum) / (1.0 + p.k_BV * deg)
    if kind == Observer.POSITION_SYNC or kind == Observer.SPEED_SYNC:
        if ref_w > 0:  # eq. 11-12's leader tracks the reference exactly: x_Ar = x_0, v_Ar = v_0
            s.obs_x_m, s.obs_v_m_s = ref_x + offset_m, ref_v
            return False
    s.obs_x_m, s.obs_v_m_s = x + v_new * dt, v_new
    return False


def write_params(p: Any, kind: str, g: ObserverGains) -> None:
    """Set a :data:`records.CONFIG` record's observer and gains (the names are the same)."""
    p["observer"] = Observer.named(kind)
    for f in fields(ObserverGains):
        p[f.name] = getattr(g, f.name)


def observer_step(p: Any, s: np.ndarray, m: np.ndarray, offset_m: np.ndarray, nb: Neighbours) -> np.ndarray:
    """:func:`observer_car` for each of N cars, in place on ``s`` (for tests and design-time checks).

    Parameters
    ----------
    p : records.CONFIG record
    s, m : ndarray
        (N,) :data:`records.STATE` and :data:`records.INPUT` arrays.
    offset_m : ndarray
        (N,) own offsets [m].
    nb : Neighbours

    Returns
    -------
    ndarray
        (N,) bool: the cars that heard no one.
    """
    f = lambda a: np.ascontiguousarray(a, dtype=np.float64)  # noqa: E731
    nx, nv, no, nw = f(nb.x_m), f(nb.v_m_s), f(nb.offset_m), f(nb.weight)
    return np.array([observer_car(p, s[i], m[i], float(offset_m[i]), (nx[i], nv[i], no[i], nw[i]))
                     for i in range(len(s))], dtype=bool)


def observer_equilibrium_residual(kind: str, g: ObserverGains, offset_m: np.ndarray, adjacency: np.ndarray,
                                  hears_ref: np.ndarray, x_r: float, v_r: float) -> np.ndarray:
    """Time derivative residual of every observer at the formation (x_hat_i = x_r + Delta_i - lag, v_hat_i = v_r).

    ``lag`` is v_r / k_bx for the first-order observer (eq. 13 keeps the whole formation that far behind a
    moving reference) and 0 for the others. At the formation, a correct observer moves exactly with the
    reference: returns v_hat_new - v_r
    for a dense adjacency (N, N). Used by tests to show each observer's equilibrium is the formation.
    """
    n = len(offset_m)
    # eq. 13 solved for v_hat settles v_r / k_bx behind the reference when moving (all cars alike, so the
    # formation itself is exact); the other observers track the reference without a lag
    lag = v_r / g.k_bx if kind == "first_order" and g.k_bx > 0 and np.any(hears_ref) else 0.0
    x = x_r + offset_m - lag
    v = np.full(n, v_r)
    nb = Neighbours(np.broadcast_to(x, (n, n)).copy(), np.broadcast_to(v, (n, n)).copy(),
                    np.broadcast_to(offset_m, (n, n)).copy(), adjacency.astype(float))
    p = np.zeros(1, CONFIG)[0]
    write_params(p, kind, g)
    p["dt_s"] = 1e-3
    s = np.zeros(n, STATE)
    s["obs_x_m"], s["obs_v_m_s"] = x, v
    m = np.zeros(n, INPUT)
    m["ref_x_m"], m["ref_v_m_s"], m["ref_weight"] = x_r, v_r, hears_ref.astype(float)
    observer_step(p, s, m, offset_m, nb)
    return s["obs_v_m_s"] - v_r
