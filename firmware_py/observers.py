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

from dataclasses import dataclass, fields

import numba
import numpy as np

KINDS = ("position_sync", "speed_sync", "first_order", "second_order")
POSITION_SYNC, SPEED_SYNC, FIRST_ORDER, SECOND_ORDER = range(4)   # codes of KINDS inside compiled code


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
def observer_car(kind: int, k: float, k_bx: float, k_bv: float, k_b: float, gamma: float, k_B: float, k_BX: float,
                 k_BV: float, stop_decel_m_s2: float, x: float, v: float, offset_m: float, nb_x: np.ndarray,
                 nb_v: np.ndarray, nb_off: np.ndarray, nb_w: np.ndarray, ref_x: float, ref_v: float, ref_w: float,
                 dt: float) -> tuple[float, float]:
    """One car's observer step (compiled). ``kind`` is an index into :data:`KINDS`. Returns (x_hat, v_hat)."""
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
        dv = min(max(v, -stop_decel_m_s2 * dt), stop_decel_m_s2 * dt)
        v_stop = v - dv
        return x + v_stop * dt, v_stop
    if kind == FIRST_ORDER:
        v_new = (k * pos_err + k_bx * ref_w * ref_pos_err + k_bv * ref_w * ref_v) / (1.0 + k_bv * ref_w)
    elif kind == SECOND_ORDER:
        vel_err = vel_sum - deg * v
        acc = k * (pos_err + gamma * vel_err) + k_b * ref_w * (ref_pos_err + gamma * (ref_v - v))
        v_new = v + acc * dt
    elif kind == POSITION_SYNC:
        v_new = k_B * pos_err
    else:  # SPEED_SYNC
        v_new = (k_BX * pos_err + k_BV * vel_sum) / (1.0 + k_BV * deg)
    if kind == POSITION_SYNC or kind == SPEED_SYNC:
        if ref_w > 0:  # the leader tracks the reference exactly: x_Ar = x_0, v_Ar = v_0
            return ref_x + offset_m, ref_v
    return x + v_new * dt, v_new


@numba.njit(cache=True)
def _observer_loop(kind, gv, x, v, offset, nbx, nbv, nboff, nbw, rx, rv, rw, dt):
    n = x.shape[0]
    xo, vo = np.empty(n), np.empty(n)
    for i in range(n):
        xo[i], vo[i] = observer_car(kind, gv[0], gv[1], gv[2], gv[3], gv[4], gv[5], gv[6], gv[7], gv[8], x[i], v[i],
                                    offset[i], nbx[i], nbv[i], nboff[i], nbw[i], rx[i], rv[i], rw[i], dt)
    return xo, vo


def gains_vector(g: ObserverGains) -> np.ndarray:
    """The gains in the order :func:`observer_car` takes them."""
    return np.array([g.k, g.k_bx, g.k_bv, g.k_b, g.gamma, g.k_B, g.k_BX, g.k_BV, g.stop_decel_m_s2])


def kind_code(kind: str) -> int:
    """Index of an observer name in :data:`KINDS`."""
    if kind not in KINDS:
        raise ValueError(f"unknown observer {kind!r}; expected one of {KINDS}")
    return KINDS.index(kind)


def observer_step(kind: str, g: ObserverGains, x: np.ndarray, v: np.ndarray, offset_m: np.ndarray,
                  nb: Neighbours, ref: RefInput, dt: float) -> tuple[np.ndarray, np.ndarray]:
    """Advance every car's observer by dt (see :func:`observer_car`).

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
    f = lambda a: np.ascontiguousarray(a, dtype=np.float64)  # noqa: E731
    return _observer_loop(kind_code(kind), gains_vector(g), f(x), f(v), f(offset_m), f(nb.x_m), f(nb.v_m_s),
                          f(nb.offset_m), f(nb.weight), f(ref.x_m), f(ref.v_m_s), f(ref.weight), float(dt))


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
    ref = RefInput(np.full(n, x_r), np.full(n, v_r), hears_ref.astype(float))
    _, v_new = observer_step(kind, g, x, v, offset_m, nb, ref, 1e-3)
    return v_new - v_r
