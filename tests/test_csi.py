"""Causal steady-state inverse: coefficients, and convergence to the exact bounded solution."""
from __future__ import annotations

import numpy as np
import pytest
import scipy.linalg

from firmware_py.csi import csi_car, csi_forcing, csi_rest, design_csi, desired_state, write_params
from firmware_py.model import model_from_params
from firmware_py.records import CONFIG, STATE
from sim_plant.params import load_car_params

DT = 0.005


@pytest.fixture(scope="module")
def model():
    return model_from_params(load_car_params())


@pytest.mark.parametrize("poles", [(-5.0, -5.0), (-3.0, -8.0)])
def test_design_coefficients(model, poles):
    d = design_csi(model.D, model.G, poles)
    Di = np.linalg.inv(model.D)
    C1, C0 = -(poles[0] + poles[1]), poles[0] * poles[1]
    assert d.C1 == pytest.approx(C1) and d.C0 == pytest.approx(C0)
    np.testing.assert_allclose(d.Pi1, C1 * Di + C0 * Di @ Di, rtol=1e-12)
    np.testing.assert_allclose(d.Pi0, C0 * Di, rtol=1e-12)
    # the forcing the kernel computes is eq. 5's right-hand side P_i1 G xi_d' + P_i0 G xi_d, xi = (x, v)
    v, a = 0.4, -0.3
    q = csi_forcing(params(d), v, a)
    np.testing.assert_allclose(q, d.Pi1 @ model.G @ [7.0, a] + d.Pi0 @ model.G @ [3.0, v], rtol=1e-12)
    # remainder property: (s^2 + C1 s + C0)(sI - D)^-1 = -(Pi1 s + Pi0) + O(s^2) at small s
    # (the minus sign is the one on the filter's right-hand side)
    for s in (1e-3, -2e-3):
        full = (s * s + C1 * s + C0) * np.linalg.inv(s * np.eye(2) - model.D)
        rem = full + (s * d.Pi1 + d.Pi0)
        assert np.abs(rem).max() < 50 * s * s * np.abs(full).max()


def test_design_rejects_unstable_poles(model):
    with pytest.raises(ValueError):
        design_csi(model.D, model.G, (-5.0, 0.5))


def bounded_solution(D, G, v0, a, t):
    """Exact bounded solution of eta' = D eta + G xi for x_dot_d = v0 + a t.

    g(t) = G xi(t) = g0 + g1 t; eta = -D^-1 g0 - D^-2 g1 - D^-1 g1 t (checked in the test below).
    """
    g0 = G[:, 1] * v0
    g1 = G[:, 1] * a
    Di = np.linalg.inv(D)
    return -(Di @ g0) - Di @ Di @ g1 - np.outer(t, Di @ g1)


def test_bounded_solution_solves_the_ode(model):
    t = np.linspace(0, 3, 7)
    D, G = model.D, model.G
    eta = bounded_solution(D, G, 0.3, 0.4, t)
    deta = np.gradient(eta, t, axis=0)
    xi_dot = 0.3 + 0.4 * t
    rhs = eta @ D.T + np.outer(xi_dot, G[:, 1])
    np.testing.assert_allclose(deta, rhs, atol=1e-9)


def params(design, model=None):
    """A CONFIG record with the CSI of ``design`` at DT (and the model's b1, b2 for eq. 3)."""
    p = np.zeros(1, CONFIG)[0]
    write_params(p, design, DT)
    p["dt_s"] = DT
    if model is not None:
        p["b1"], p["b2"] = model.b1, model.b2
    return p


def run_filter(design, v_of_t, a_of_t, T):
    """The compiled CSI the core runs, from w = 0, on shaped speeds v(t) and accelerations a(t)."""
    n = int(round(T / DT))
    t = np.arange(n + 1) * DT
    v, a = v_of_t(t), a_of_t(t)
    p, s = params(design), np.zeros(1, STATE)[0]
    s["csi_q"] = csi_forcing(p, v[0], a[0])
    out = np.zeros((n + 1, 4))
    for k in range(1, n + 1):
        s["shp_v_m_s"], s["shp_a_m_s2"] = v[k], a[k]
        csi_car(p, s)
        out[k] = s["csi_w"]
    return t, out


def steady_state(p, v):
    """The filter's rest state for each speed in v, by :func:`csi_rest` (what the core arms with)."""
    s = np.zeros(len(v), STATE)
    for i, vi in enumerate(v):
        csi_rest(p, s[i], vi)
    return s


@pytest.mark.parametrize("poles", [(-5.0, -5.0), (-3.0, -8.0)])
@pytest.mark.parametrize("v0", [0.5, -0.5])
def test_speed_step_converges_to_bounded_solution(model, poles, v0):
    design = design_csi(model.D, model.G, poles)
    t, w = run_filter(design, lambda t: np.full_like(t, v0), lambda t: np.zeros_like(t), 20.0)
    exact = bounded_solution(model.D, model.G, v0, 0.0, t)
    err = np.abs(w[:, 0:2] - exact).max(axis=1)
    assert err[0] > 1e-3            # starts away from it (the filter starts at zero)...
    assert err[-1] < 1e-9           # ...and converges to the exact bounded solution
    assert np.abs(w[-1, 2:4]).max() < 1e-9  # at rest
    np.testing.assert_allclose(w[-1], steady_state(params(design), np.array([v0]))["csi_w"][0], atol=1e-9)


@pytest.mark.parametrize("poles", [(-5.0, -5.0), (-3.0, -8.0)])
@pytest.mark.parametrize("v0,acc", [(0.0, 0.2), (0.5, -0.3)])
def test_speed_ramp_converges_to_bounded_solution(model, poles, v0, acc):
    design = design_csi(model.D, model.G, poles)
    t, w = run_filter(design, lambda t: v0 + acc * t, lambda t: np.full_like(t, acc), 20.0)
    exact = bounded_solution(model.D, model.G, v0, acc, t)
    err = np.abs(w[:, 0:2] - exact).max(axis=1)
    assert err[0] > 1e-4
    assert err[-1] < 1e-9 * max(1.0, np.abs(exact[-1]).max())
    # derivative states track eta' = -D^-1 g1
    deta = -np.linalg.inv(model.D) @ (model.G[:, 1] * acc)
    np.testing.assert_allclose(w[-1, 2:4], deta, atol=1e-9)


def test_steady_state_is_minus_Dinv_G_xi(model):
    design = design_csi(model.D, model.G, (-5.0, -5.0))
    p = params(design)
    v = np.array([-1.0, 0.0, 0.25, 0.7])
    s = steady_state(p, v)
    ss = s["csi_w"].copy()
    for i, vi in enumerate(v):
        xi = np.array([123.0, vi])  # position does not enter (G's first column is zero)
        np.testing.assert_allclose(ss[i, 0:2], -np.linalg.inv(model.D) @ model.G @ xi, rtol=1e-12, atol=1e-15)
        np.testing.assert_array_equal(ss[i, 2:4], [0.0, 0.0])
        # the forcing it starts with is that of the speed (eq. 5's P_i0 G xi)
        np.testing.assert_allclose(s["csi_q"][i], design.G[0, 1] * vi * design.Pi0[:, 0], rtol=1e-12, atol=1e-15)
    # and it is an equilibrium of the discrete filter: a step at the same speed, no acceleration, stays there
    s["shp_v_m_s"], s["shp_a_m_s2"] = v, 0.0
    for i in range(len(v)):
        csi_car(p, s[i])
    np.testing.assert_allclose(s["csi_w"], ss, atol=1e-12)


def test_naive_integration_diverges_from_bounded_solution(model):
    """eta' = D eta + G xi integrated forward from the bounded value drifts off it (D has a +pole)."""
    D, G = model.D, model.G
    v0 = 0.5
    eta_b = bounded_solution(D, G, v0, 0.0, np.array([0.0]))[0]
    # exact propagation with the matrix exponential, from a start off by 1e-6 rad (sensor noise, rounding)
    eta0 = eta_b + np.array([1e-6, 0.0])
    g = G[:, 1] * v0
    M = np.zeros((3, 3))
    M[:2, :2], M[:2, 2] = D, g
    errs = []
    for T in (0.0, 1.0, 2.0, 3.0):
        E = scipy.linalg.expm(M * T)
        eta = E[:2, :2] @ eta0 + E[:2, 2]
        errs.append(np.abs(eta - eta_b).max())
    assert errs[0] < 1e-5
    assert errs[-1] > 1e3 * errs[0] and errs[-1] > 1.0  # grows like exp(p t): unbounded
    assert all(b > a for a, b in zip(errs, errs[1:]))
    # even from exactly zero (the filter's start), naive integration does not approach the bounded value
    E = scipy.linalg.expm(M * 3.0)
    eta = E[:, 2][:2]
    assert np.abs(eta - eta_b).max() > 1.0
    # while the CSI filter from zero converges to it (test above): they differ
    design = design_csi(D, G, (-5.0, -5.0))
    _, w = run_filter(design, lambda t: np.full_like(t, v0), lambda t: np.zeros_like(t), 6.0)
    assert np.abs(w[-1, 0:2] - eta_b).max() < 1e-6 * np.abs(eta_b).max()


@pytest.mark.parametrize("acc", [0.3, -0.2])
def test_desired_state_on_a_ramp_is_the_steady_lean(model, acc):
    """Constant acceleration needs a constant lean: psi_ddot = 0 = a2 psi + b2 u and x_ddot = a1 psi + b1 u = acc,
    so psi = acc / (a1 - b1 a2 / b2), leaning into the acceleration; the CSI's X_d must be that."""
    design = design_csi(model.D, model.G, (-5.0, -5.0))
    t, w = run_filter(design, lambda t: 0.1 + acc * t, lambda t: np.full_like(t, acc), 20.0)
    v_end = 0.1 + acc * t[-1]
    s = np.zeros(1, STATE)[0]
    s["shp_x_m"], s["shp_v_m_s"], s["csi_w"] = 0.0, v_end, w[-1]
    Xd = desired_state(params(design, model), s)
    lean = acc / (model.a1 - model.b1 * model.a2 / model.b2)
    assert np.sign(lean) == np.sign(acc)          # forward acceleration: lean forward (psi > 0)
    assert Xd[2] == pytest.approx(lean, rel=1e-6)
    assert Xd[3] == pytest.approx(0.0, abs=1e-6)  # the lean is constant
    assert Xd[1] == v_end
