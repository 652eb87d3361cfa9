"""The controller's linear model: non-minimum phase, and equal to the Jacobian of the nonlinear plant."""
from __future__ import annotations

import numpy as np
import pytest

from firmware_py.model import model_from_params
from sim_plant.params import load_car_params
from sim_plant.physics import NSTATE, _accels, pack_params


@pytest.fixture(scope="module")
def ideal_car():
    # no friction, no motor gain mismatch: the linear model's assumptions exactly
    return load_car_params({"motor": {"friction_nm_s_rad": 0, "gain_mismatch": 0}})


def test_non_minimum_phase_and_zero_dynamics_poles(ideal_car):
    m = model_from_params(ideal_car)
    assert m.non_minimum_phase is True
    ev = np.sort(np.linalg.eigvals(m.D))
    p = m.zero_dynamics_pole_rad_s
    assert p > 0
    # eigenvalues of D are exactly -p and +p (real)
    assert np.allclose(ev.imag, 0.0, atol=1e-9 * p)
    np.testing.assert_allclose(ev.real, [-p, p], rtol=1e-9)
    # p^2 = d / (c + b r) computed independently from the physical parameters
    c = ideal_car
    b = c.body_mass_kg * c.com_height_m
    cc = c.body_inertia_kg_m2 + c.body_mass_kg * c.com_height_m ** 2
    d = c.body_mass_kg * c.gravity_m_s2 * c.com_height_m
    np.testing.assert_allclose(p ** 2, d / (cc + b * c.wheel_radius_m), rtol=1e-12)


def test_minimum_phase_check_is_not_constant(ideal_car):
    # the property must be able to say False: a D with only stable poles
    m = model_from_params(ideal_car)
    from dataclasses import replace
    stable = replace(m, D=np.array([[-1.0, 0.0], [0.0, -2.0]]))
    assert stable.non_minimum_phase is False


def _acc(state4: np.ndarray, tau: float, pp: np.ndarray) -> np.ndarray:
    s = np.zeros(NSTATE)
    s[0:4] = state4
    s[6] = s[7] = 0.5 * tau  # total torque split equally: no yaw
    xdd, pdd, _ = _accels(s, pp)
    return np.array([xdd, pdd])


def test_linear_model_is_jacobian_of_nonlinear_plant(ideal_car):
    m = model_from_params(ideal_car)
    pp = pack_params(ideal_car)
    x0 = np.zeros(4)
    h = 1e-6
    J = np.zeros((2, 4))
    for j in range(4):
        e = np.zeros(4)
        e[j] = h
        J[:, j] = (_acc(x0 + e, 0.0, pp) - _acc(x0 - e, 0.0, pp)) / (2 * h)
    Ju = (_acc(x0, h, pp) - _acc(x0, -h, pp)) / (2 * h)
    # rows 1 and 3 of A, B hold the accelerations; rows 0 and 2 are kinematics
    A_acc = m.A[[1, 3], :]
    B_acc = m.B[[1, 3], 0]
    scale_A = np.abs(A_acc).max()
    np.testing.assert_allclose(J, A_acc, rtol=1e-6, atol=1e-6 * scale_A)
    np.testing.assert_allclose(Ju, B_acc, rtol=1e-6, atol=1e-6 * np.abs(B_acc).max())
    np.testing.assert_array_equal(m.A[0], [0, 1, 0, 0])
    np.testing.assert_array_equal(m.A[2], [0, 0, 0, 1])
    assert m.B[0, 0] == 0 and m.B[2, 0] == 0
    # the upright car at rest is an equilibrium of the nonlinear plant
    np.testing.assert_array_equal(_acc(x0, 0.0, pp), [0.0, 0.0])


def test_sign_convention(ideal_car):
    m = model_from_params(ideal_car)
    pp = pack_params(ideal_car)
    # positive torque accelerates forward and pitches the body back, in both models
    assert m.b1 > 0 and m.b2 < 0
    xdd, pdd = _acc(np.zeros(4), 0.2, pp)
    assert xdd > 0 and pdd < 0
    # gravity: a body leaning forward (psi > 0) falls further forward and drags the axle back
    assert m.a2 > 0 and m.a1 < 0
    xdd, pdd = _acc(np.array([0, 0, 0.05, 0]), 0.0, pp)
    assert pdd > 0 and xdd < 0
