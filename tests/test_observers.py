"""Distributed observers: the formation is their equilibrium, and they converge to it."""
from __future__ import annotations

import pathlib

import numpy as np
import pytest
from hypothesis import given, settings, strategies as st

from firmware_py import observers
from firmware_py.observers import Neighbours, ObserverGains, RefInput, observer_equilibrium_residual, write_params
from firmware_py.records import CONFIG, INPUT, STATE
from base.config import load_scenario

ROOT = pathlib.Path(__file__).resolve().parent.parent
PAPER = ROOT / "scenarios" / "paper"
DT = 0.005

finite = dict(allow_nan=False, allow_infinity=False)


def observer_step(kind, g, x, v, offset_m, nb, ref, dt):
    """The compiled observer the core runs (:func:`observers.observer_car`), for N cars: new (x_hat, v_hat)."""
    p = np.zeros(1, CONFIG)[0]
    write_params(p, kind, g)
    p["dt_s"] = dt
    s, m = np.zeros(len(x), STATE), np.zeros(len(x), INPUT)
    s["obs_x_m"], s["obs_v_m_s"] = x, v
    m["ref_x_m"], m["ref_v_m_s"], m["ref_weight"] = ref.x_m, ref.v_m_s, ref.weight
    observers.observer_step(p, s, m, offset_m, nb)
    return s["obs_x_m"].copy(), s["obs_v_m_s"].copy()


@st.composite
def connected_graph(draw, min_n=2, max_n=8):
    """Symmetric 0/1 adjacency of a random connected undirected graph (random spanning tree + extra edges)."""
    n = draw(st.integers(min_n, max_n))
    A = np.zeros((n, n))
    for i in range(1, n):
        j = draw(st.integers(0, i - 1))
        A[i, j] = A[j, i] = 1.0
    for _ in range(draw(st.integers(0, n))):
        i, j = draw(st.integers(0, n - 1)), draw(st.integers(0, n - 1))
        if i != j:
            A[i, j] = A[j, i] = 1.0
    return A


gains_st = st.builds(ObserverGains, k=st.floats(0.1, 5.0), k_bx=st.floats(0.1, 5.0), k_bv=st.floats(0.1, 5.0),
                     k_b=st.floats(0.1, 5.0), gamma=st.floats(0.1, 5.0), k_B=st.floats(0.1, 5.0),
                     k_BX=st.floats(0.1, 5.0), k_BV=st.floats(0.1, 5.0))


def _tol(x_r, offsets, v_r):
    return 1e-9 * (1.0 + abs(x_r) + np.abs(offsets).max() + abs(v_r))


@settings(database=None, max_examples=60, deadline=None)
@given(A=connected_graph(), data=st.data(), g=gains_st, x_r=st.floats(-100, 100, **finite),
       v_r=st.floats(-2, 2, **finite))
def test_second_order_equilibrium_is_formation(A, data, g, x_r, v_r):
    n = len(A)
    off = np.array(data.draw(st.lists(st.floats(-50, 50, **finite), min_size=n, max_size=n)))
    hears = np.array(data.draw(st.lists(st.booleans(), min_size=n, max_size=n)))
    res = observer_equilibrium_residual("second_order", g, off, A, hears, x_r, v_r)
    assert np.abs(res).max() <= _tol(x_r, off, v_r)


@settings(database=None, max_examples=60, deadline=None)
@given(A=connected_graph(), data=st.data(), g=gains_st, x_r=st.floats(-100, 100, **finite))
def test_first_order_equilibrium_is_formation_at_rest(A, data, g, x_r):
    n = len(A)
    off = np.array(data.draw(st.lists(st.floats(-50, 50, **finite), min_size=n, max_size=n)))
    hears = np.array(data.draw(st.lists(st.booleans(), min_size=n, max_size=n)))
    res0 = observer_equilibrium_residual("first_order", g, off, A, hears, x_r, 0.0)
    assert np.abs(res0).max() <= _tol(x_r, off, 0.0)


@settings(database=None, max_examples=60, deadline=None)
@given(A=connected_graph(), data=st.data(), g=gains_st, x_r=st.floats(-100, 100, **finite),
       v_r=st.floats(-2, 2, **finite))
def test_first_order_moving_formation_is_equilibrium_with_common_lag(A, data, g, x_r, v_r):
    """Eq. 13 is implicit in v_hat: at speed v_r every car that hears the reference settles v_r / k_bx behind
    x_r + Delta_i. The formation (x_i - x_j = Delta_i - Delta_j) is still exact, with all cars hearing it."""
    n = len(A)
    off = np.array(data.draw(st.lists(st.floats(-50, 50, **finite), min_size=n, max_size=n)))
    x = x_r - v_r / g.k_bx + off
    v = np.full(n, v_r)
    nb = Neighbours(np.broadcast_to(x, (n, n)).copy(), np.broadcast_to(v, (n, n)).copy(),
                    np.broadcast_to(off, (n, n)).copy(), A)
    x_new, v_new = observer_step("first_order", g, x, v, off, nb, RefInput(np.full(n, x_r), v, np.ones(n)), 1e-3)
    assert np.abs(v_new - v_r).max() <= 1e-9 * (1 + abs(x_r) + np.abs(off).max() + abs(v_r / g.k_bx)) * (1 + g.k_bx)


def test_first_order_equilibrium_residual_any_reference_speed():
    # (plain examples, not hypothesis: an xfail property test would spend seconds shrinking)
    rng = np.random.default_rng(3)
    for n in (2, 3, 5):
        A = np.ones((n, n)) - np.eye(n)
        off = rng.uniform(-5, 5, n)
        for v_r in (0.5, -0.5):
            res = observer_equilibrium_residual("first_order", ObserverGains(), off, A, np.ones(n, bool), 1.0, v_r)
            assert np.abs(res).max() <= _tol(1.0, off, v_r)


@settings(database=None, max_examples=40, deadline=None)
@given(g=gains_st, x_r=st.floats(-100, 100, **finite), d=st.floats(-20, 20, **finite), leader=st.integers(0, 1))
def test_sync_observers_equilibrium_at_rest(g, x_r, d, leader):
    A = np.array([[0.0, 1.0], [1.0, 0.0]])
    off = np.array([0.0, d])
    hears = np.zeros(2, bool)
    hears[leader] = True
    for kind in ("position_sync", "speed_sync"):
        res = observer_equilibrium_residual(kind, g, off, A, hears, x_r, 0.0)
        assert np.abs(res).max() <= _tol(x_r, off, 0.0)


def test_residual_detects_a_non_equilibrium():
    # the residual is not identically zero: a position-sync follower lags a moving leader
    A = np.array([[0.0, 1.0], [1.0, 0.0]])
    res = observer_equilibrium_residual("position_sync", ObserverGains(), np.zeros(2), A, np.array([True, False]),
                                        0.0, 0.5)
    assert res[0] == pytest.approx(0.0, abs=1e-12) and res[1] == pytest.approx(-0.5)


# ------------------------------------------------------------------ iterating the observer alone
def _setup(name):
    sc = load_scenario(PAPER / f"{name}.yaml")
    ids = sc.robot_ids
    n = len(ids)
    pos = {r: i for i, r in enumerate(ids)}
    A = np.zeros((n, n))
    for a, b in sc.topology.edges:
        A[pos[b], pos[a]] = 1.0  # b hears a
        if not sc.topology.directed:
            A[pos[a], pos[b]] = 1.0
    g = sc.gains
    gains = ObserverGains.from_attrs(g)
    off = np.array([r.offset_m for r in sc.robots])
    x0 = np.array([r.x0_m for r in sc.robots])
    hears = np.array([r in sc.topology.reference_to for r in ids], dtype=float)
    return sc, A, gains, off, x0, hears


def _iterate(kind, A, gains, off, x, v, hears, x_r0, v_of_t, T):
    n = len(off)
    x, v = x.copy(), v.copy()
    xr = x_r0
    steps = int(round(T / DT))
    for k in range(steps):
        vr = v_of_t(k * DT)
        nb = Neighbours(np.broadcast_to(x, (n, n)).copy(), np.broadcast_to(v, (n, n)).copy(),
                        np.broadcast_to(off, (n, n)).copy(), A)
        x, v = observer_step(kind, gains, x, v, off, nb, RefInput(np.full(n, xr), np.full(n, vr), hears), DT)
        xr += vr * DT
    return x, v, xr


def _formation_err(x, off):
    rel = x - off
    return rel.max() - rel.min()


@pytest.mark.parametrize("name", ["first_order_undirected", "second_order_undirected"])
def test_undirected_observers_converge_to_formation(name):
    sc, A, gains, off, x0, hears = _setup(name)
    assert _formation_err(x0, off) > 3.0  # they start far from it
    x, v, xr = _iterate(sc.observer, A, gains, off, x0, np.zeros(3), hears, sc.reference.x0_m, lambda t: 0.5, 19.0)
    # x_A - x_B = -4, x_A - x_C = -2, x_B - x_C = 2
    np.testing.assert_allclose([x[0] - x[1], x[0] - x[2], x[1] - x[2]], [-4.0, -2.0, 2.0], atol=1e-3)
    np.testing.assert_allclose(v, 0.5, atol=1e-3)
    # with the reference: second order exactly; first order v_r / k_bx behind it (eq. 13, see above)
    lag = 0.5 / gains.k_bx if sc.observer == "first_order" else 0.0
    np.testing.assert_allclose(x - off, xr - lag, atol=1e-3)


def test_directed_first_order_steady_error_while_moving_vanishes_at_rest():
    sc, A, gains, off, x0, hears = _setup("first_order_directed")
    x, v, xr = _iterate("first_order", A, gains, off, x0, np.zeros(3), hears, sc.reference.x0_m,
                        lambda t: 0.5, 60.0)
    moving = _formation_err(x, off)
    np.testing.assert_allclose(v, 0.5, atol=1e-3)     # speeds still agree
    assert moving > 0.1                                # but the formation is off: a steady error
    # it is steady: another 5 s do not change it
    x2, v2, xr2 = _iterate("first_order", A, gains, off, x, v, hears, xr, lambda t: 0.5, 5.0)
    assert _formation_err(x2, off) == pytest.approx(moving, abs=1e-3)
    # the reference stops: the error vanishes
    x3, v3, _ = _iterate("first_order", A, gains, off, x2, v2, hears, xr2, lambda t: 0.0, 40.0)
    assert _formation_err(x3, off) < 1e-3
    np.testing.assert_allclose(v3, 0.0, atol=1e-3)


def test_directed_second_order_closer_to_formation_than_first_order():
    res = {}
    for name in ("first_order_directed", "second_order_directed"):
        sc, A, gains, off, x0, hears = _setup(name)
        x, v, _ = _iterate(sc.observer, A, gains, off, x0, np.zeros(3), hears, sc.reference.x0_m,
                           lambda t: 0.5, 19.0)
        res[name] = _formation_err(x, off)
    assert res["second_order_directed"] < res["first_order_directed"]


@pytest.mark.parametrize("kind", ["second_order", "first_order"])
def test_isolated_car_stops_at_stop_deceleration(kind):
    g = ObserverGains(stop_decel_m_s2=0.5)
    x, v = np.array([0.0]), np.array([0.5])
    nb = Neighbours.none(1)
    ref = RefInput(np.zeros(1), np.zeros(1), np.zeros(1))
    vs, xs = [], []
    for _ in range(400):  # 2 s
        x, v = observer_step(kind, g, x, v, np.zeros(1), nb, ref, DT)
        vs.append(v[0])
        xs.append(x[0])
    t = (np.arange(400) + 1) * DT
    np.testing.assert_allclose(vs, np.maximum(0.5 - 0.5 * t, 0.0), atol=1e-12)
    assert vs[-1] == 0.0 and vs[50] < 0.5          # did not hold its speed, stopped and stays stopped
    assert np.all(np.diff(xs) >= 0) and xs[-1] == pytest.approx(0.25, abs=0.01)  # 0.5^2 / (2 * 0.5)
    # the core is told it is isolated (its beacon says STOPPING)
    p = np.zeros(1, CONFIG)[0]
    write_params(p, kind, g)
    p["dt_s"] = DT
    s, m = np.zeros(1, STATE), np.zeros(1, INPUT)
    assert observers.observer_step(p, s, m, np.zeros(1), nb)[0]
    m["ref_weight"] = 1.0
    assert not observers.observer_step(p, s, m, np.zeros(1), nb)[0]
    # and from a negative speed it brakes the other way
    x, v = observer_step(kind, g, np.zeros(1), np.array([-0.5]), np.zeros(1), nb, ref, DT)
    assert v[0] == pytest.approx(-0.5 + 0.5 * DT)


def test_observer_gains_from_a_scenario_take_every_paper_gain_by_name() -> None:
    from base.config import Gains

    g = Gains(k=2.0, k_bx=3.0, k_bv=4.0, k_b=5.0, gamma=6.0, k_B=7.0, k_BX=8.0, k_BV=9.0)
    og = ObserverGains.from_attrs(g, stop_decel_m_s2=0.25)
    assert (og.k, og.k_bx, og.k_bv, og.k_b, og.gamma, og.k_B, og.k_BX, og.k_BV) == (2, 3, 4, 5, 6, 7, 8, 9)
    assert og.stop_decel_m_s2 == 0.25
    assert ObserverGains.from_attrs(g).stop_decel_m_s2 == ObserverGains().stop_decel_m_s2


def test_unknown_observer_is_refused_by_name():
    with pytest.raises(ValueError, match="unknown observer 'third_order'.*first_order"):
        observers.Observer.named("third_order")
    assert [observers.Observer.named(k) for k in observers.KINDS] == list(observers.Observer)
