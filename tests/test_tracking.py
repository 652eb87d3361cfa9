"""Tracking gains (LQR, LQI, pole placement), heading hold and torque saturation."""
from __future__ import annotations

import pathlib

import numpy as np
import pytest

from firmware_py import core
from firmware_py.model import model_from_params
from firmware_py.records import CONFIG, INPUT, STATE
from firmware_py.tracking import (closed_loop_eigenvalues, delayed_closed_loop_eigenvalues, delayed_lqi_gain,
                                  discretise, feedforward_torque, heading_hold, integrate_error, lqi_gain, lqr_gain,
                                  placement_gain, split_and_saturate, tracking_law)
from sim_plant.params import load_car_params
from sim_plant.physics import _accels, pack_params, NSTATE
from base.config import load_scenario
from tests.core_helpers import one_car_inputs

ROOT = pathlib.Path(__file__).resolve().parent.parent
PAPER = sorted((ROOT / "scenarios" / "paper").glob("*.yaml"))
DT = 0.005
Q = (100.0, 100.0, 10.0, 1.0)


@pytest.fixture(scope="module")
def m():
    return model_from_params(load_car_params())


def test_discretise_matches_expm_and_is_zoh(m):
    Ad, Bd = discretise(m.A, m.B, DT)
    # zero-order hold: Bd = int_0^dt e^{A s} ds B, by a fine midpoint sum
    s = (np.arange(4000) + 0.5) * DT / 4000
    import scipy.linalg
    integ = sum(scipy.linalg.expm(m.A * si) for si in s) * (DT / 4000)
    np.testing.assert_allclose(Bd, integ @ m.B, rtol=1e-6)
    np.testing.assert_allclose(Ad, scipy.linalg.expm(m.A * DT), rtol=1e-12)


def test_open_loop_is_unstable(m):
    # so the stability tests below are not trivially true
    assert np.max(np.linalg.eigvals(m.A).real) > 1.0
    Ad, _ = discretise(m.A, m.B, DT)
    assert np.max(np.abs(np.linalg.eigvals(Ad))) > 1.0


@pytest.mark.parametrize("q,r", [(Q, 10.0), ((10.0, 1.0, 10.0, 1.0), 10.0), ((1.0, 1.0, 1.0, 1.0), 0.1)])
def test_discrete_lqr_closed_loop_inside_unit_circle(m, q, r):
    K = lqr_gain(m.A, m.B, q, r, DT)
    assert K.shape == (4,)
    Ad, Bd = discretise(m.A, m.B, DT)
    z = np.linalg.eigvals(Ad - Bd @ K.reshape(1, -1))
    assert np.all(np.abs(z) < 1.0), z


@pytest.mark.parametrize("q,r", [(Q, 10.0), ((10.0, 1.0, 10.0, 1.0), 10.0)])
def test_continuous_lqr_closed_loop_left_half_plane(m, q, r):
    K = lqr_gain(m.A, m.B, q, r)
    ev = closed_loop_eigenvalues(m.A, m.B, K)
    assert np.all(ev.real < 0), ev
    # and it is optimal: no small perturbation of K lowers the cost x0' P x0 (checked via Lyapunov)
    import scipy.linalg
    Qm, R = np.diag(q), np.array([[r]])

    def cost(Kx):
        Acl = m.A - m.B @ Kx.reshape(1, -1)
        P = scipy.linalg.solve_continuous_lyapunov(Acl.T, -(Qm + Kx.reshape(-1, 1) * r @ Kx.reshape(1, -1)))
        return np.trace(P)

    c0 = cost(K)
    rng = np.random.default_rng(0)
    for _ in range(5):
        assert cost(K * (1 + 1e-3 * rng.standard_normal(4))) >= c0 * (1 - 1e-9)


def test_lqi_augmented_closed_loop_stable(m):
    K, k_i = lqi_gain(m.A, m.B, Q, 50.0, 10.0, DT)
    assert k_i != 0.0
    Aa = np.zeros((5, 5))
    Aa[:4, :4] = m.A
    Aa[4, 0] = -1.0
    Ba = np.vstack([m.B, [[0.0]]])
    Ad, Bd = discretise(Aa, Ba, DT)
    Ka = np.concatenate([K, [k_i]]).reshape(1, -1)
    assert np.all(np.abs(np.linalg.eigvals(Ad - Bd @ Ka)) < 1.0)
    # the integrator as the core implements it (forward Euler xi += (x_d - x) dt) is stable too
    Ad4, Bd4 = discretise(m.A, m.B, DT)
    Acl = np.zeros((5, 5))
    Acl[:4, :4] = Ad4 - Bd4 @ K.reshape(1, -1)
    Acl[:4, 4] = -(Bd4 * k_i).ravel()
    Acl[4, 0] = -DT
    Acl[4, 4] = 1.0
    assert np.all(np.abs(np.linalg.eigvals(Acl)) < 1.0)


@pytest.mark.parametrize("poles", [(-2.0, -3.0, -12.0, -14.0), (-1.0, -4.0, -9.0, -20.0)])
def test_placement_places_requested_poles(m, poles):
    K = placement_gain(m.A, m.B, poles)
    ev = np.sort(closed_loop_eigenvalues(m.A, m.B, K).real)
    np.testing.assert_allclose(ev, np.sort(poles), rtol=1e-6)
    assert np.allclose(closed_loop_eigenvalues(m.A, m.B, K).imag, 0.0, atol=1e-6)


def _records(**fields):
    """A CONFIG record and one car's STATE and INPUT records, with the named fields set."""
    p, s, m = np.zeros(1, CONFIG)[0], np.zeros(1, STATE)[0], np.zeros(1, INPUT)[0]
    for k, v in fields.items():
        next(r for r in (p, s, m) if k in r.dtype.names)[k] = v
    return p, s, m


def test_tracking_law_is_eq_10_with_integral_and_delay_terms():
    K = np.array([1.0, 2.0, 3.0, 4.0])
    # X = (x, v, pitch, gyro - bias): (0.5, 1.0, 0.1, 0.3 - 0.1)
    p, s, m = _records(K=K, k_i=2.0, k_u=0.5, x_m=0.5, v_m_s=1.0, pitch_rad=0.1, gyro_bias_rad_s=0.1,
                       gyro_pitch_rad_s=0.3, xi_m_s=0.25, u_prev_nm=0.4)
    X_d = (1.0, 0.0, 0.0, 0.0)
    u, e_x = tracking_law(p, s, m, X_d, 0.5)
    e = np.array(X_d) - np.array([0.5, 1.0, 0.1, 0.2])
    assert u == pytest.approx(0.5 + K @ e - 2.0 * 0.25 - 0.5 * 0.4, rel=1e-12) and e_x == 0.5
    # the paper's law alone (no integral, no delay term, no feed-forward) is K (X_d - X)
    p["k_i"] = p["k_u"] = 0.0
    assert tracking_law(p, s, m, X_d, 0.0)[0] == pytest.approx(K @ e, rel=1e-12)


def test_integral_is_clamped():
    p, s, _ = _records(dt_s=DT, integral_limit_m_s=0.1)
    for _ in range(100):
        integrate_error(p, s, 1.0)
    assert s["xi_m_s"] == 0.1
    integrate_error(p, s, -2.0)
    assert s["xi_m_s"] == pytest.approx(0.1 - 2.0 * DT)


def test_feedforward_is_zero_unless_asked_and_inverts_the_pitch_channel(m):
    p, s, _ = _records(C1=10.0, C0=25.0, a2=m.a2, b2=m.b2, csi_w=[0.1, 0.0, 0.2, 0.0], csi_q=[0.3, 0.0])
    assert feedforward_torque(p, s) == 0.0
    p["feedforward"] = True
    psi_dd = -10.0 * 0.2 - 25.0 * 0.1 - 0.3                # eq. 5 solved for eta_d1''
    u_d = feedforward_torque(p, s)
    assert u_d == pytest.approx((psi_dd - m.a2 * 0.1) / m.b2)
    assert m.a2 * 0.1 + m.b2 * u_d == pytest.approx(psi_dd)  # psi'' = a2 psi + b2 u


def test_split_and_saturate_clips_and_flags():
    p = _records(torque_max_nm=0.4)[0]
    u = [0.2, 1.0, -1.0, 0.0, 0.8]
    diff = [0.0, 0.0, 0.0, 1.0, 0.0]
    tl, tr, sat = np.array([split_and_saturate(p, ui, di) for ui, di in zip(u, diff)]).T
    np.testing.assert_allclose(tl, [0.1, 0.4, -0.4, -0.4, 0.4])
    np.testing.assert_allclose(tr, [0.1, 0.4, -0.4, 0.4, 0.4])
    np.testing.assert_array_equal(sat, [False, True, True, True, False])  # 0.8 -> 0.4 each: exactly at the limit
    assert np.all(np.abs(tl) <= 0.4) and np.all(np.abs(tr) <= 0.4)
    # unclipped: total and difference are reproduced
    np.testing.assert_allclose(tl[0] + tr[0], 0.2)


def test_heading_hold_sign_restores_heading():
    p = _records(heading_kp_nm_rad=0.05, heading_kd_nm_s_rad=0.02, torque_max_nm=0.4)[0]
    tl, tr = [], []
    for yaw, rate in ((0.1, 0.0), (-0.1, 0.0), (0.0, 0.2)):
        _, s, m = _records(yaw_rad=yaw, gyro_yaw_rad_s=rate)
        left, right, _ = split_and_saturate(p, 0.0, heading_hold(p, s, m))
        tl.append(left)
        tr.append(right)
    assert tr[0] < tl[0]      # positive yaw -> tau_R < tau_L
    assert tr[1] > tl[1]
    assert tr[2] < tl[2]      # positive yaw rate is damped
    # in the plant, tau_R < tau_L gives a negative yaw acceleration: the correction opposes positive yaw
    pp = pack_params(load_car_params())
    s = np.zeros(NSTATE)
    s[6], s[7] = tl[0], tr[0]
    assert _accels(s, pp)[2] < 0


@pytest.mark.parametrize("path", PAPER, ids=[p.stem for p in PAPER])
def test_paper_scenario_core_config_discrete_closed_loop_stable(path):
    sc = load_scenario(path)
    cfg = core.make_config(sc, load_car_params())
    dt = 1.0 / sc.rates.control_hz
    Ad, Bd = discretise(cfg.model.A, cfg.model.B, dt)
    Acl = np.zeros((5, 5))
    Acl[:4, :4] = Ad - Bd @ cfg.K.reshape(1, -1)
    Acl[:4, 4] = -(Bd * cfg.k_i).ravel()
    Acl[4, 0] = -dt
    Acl[4, 4] = 1.0
    z = np.linalg.eigvals(Acl if cfg.k_i else Acl[:4, :4])
    assert np.all(np.abs(z) < 1.0), (path.name, z)


def test_core_config_honours_controller_method():
    from base.config import parse_scenario
    base = {"name": "t", "duration": 1.0, "robots": [{"id": "A"}]}
    poles = [-2.0, -3.0, -12.0, -14.0]
    cfg = core.make_config(parse_scenario({**base, "controller": {"method": "place", "poles": poles}}),
                           load_car_params())
    # placed on the sampled loop with its one-sample command delay: z = exp(p dt), plus the delay pole
    z = np.sort(np.abs(delayed_closed_loop_eigenvalues(cfg.model.A, cfg.model.B, cfg.K, 0.0, cfg.k_u, 1 / 200)))
    want = np.sort(np.concatenate([np.exp(np.array(poles) / 200), [0.1], [1.0]]))  # 1.0: the unused integrator
    np.testing.assert_allclose(z, want, rtol=1e-6, atol=1e-9)
    assert cfg.k_i == 0.0
    # lqr without the integral: the paper's law, the discrete LQR gain at the control period, designed
    # with the loop's one-sample command delay (k_u feeds back the previous command)
    cfg = core.make_config(parse_scenario({**base, "controller": {"integral_weight": 0.0}}), load_car_params())
    m = cfg.model
    K, k_i, k_u = delayed_lqi_gain(m.A, m.B, (100.0, 100.0, 10.0, 1.0), 0.0, 10.0, 1 / 200)
    np.testing.assert_allclose(cfg.K, K, rtol=1e-12)
    assert cfg.k_i == 0.0 and k_i == 0.0 and cfg.k_u == pytest.approx(k_u) and k_u != 0.0
    # the default (with the integral) is stable on the delayed sampled loop
    cfg = core.make_config(parse_scenario(base), load_car_params())
    z = delayed_closed_loop_eigenvalues(m.A, m.B, cfg.K, cfg.k_i, cfg.k_u, 1 / 200)
    assert np.all(np.abs(z) < 1.0), np.abs(z)


def test_core_n_cars_bit_identical_to_single_cars():
    """The core works on arrays of cars; car i of an N-car step equals a 1-car step on car i's inputs, bit for bit."""
    from firmware_py.observers import Neighbours, RefInput
    from base.config import parse_scenario
    sc = parse_scenario({"name": "t", "duration": 1.0, "observer": "second_order",
                         "topology": {"edges": [["A", "B"], ["B", "C"]], "reference_to": ["A"]},
                         "robots": [{"id": "A", "offset": 0.0, "x0": 0.0}, {"id": "B", "offset": 1.0, "x0": 0.3},
                                    {"id": "C", "offset": 2.0, "x0": 0.9}]})
    car = load_car_params()
    n = 3
    cfg = core.make_config(sc, car)
    cfgs = [core.make_config(sc, car, [r]) for r in sc.robot_ids]
    st = core.init_state(np.array([0.0, 0.3, 0.9]))
    sts = [core.init_state(np.array([x])) for x in (0.0, 0.3, 0.9)]
    rng = np.random.default_rng(11)
    for k in range(300):
        inp = core.CoreInputs(rng.normal(0, 0.05, n), rng.normal(0, 0.01, n), rng.normal(0, 0.1, n),
                              9.81 + rng.normal(0, 0.1, n), rng.integers(0, 40, (n, 2)) + k, np.ones(n, bool),
                              Neighbours(rng.normal(0, 1, (n, 1)), rng.normal(0, 0.5, (n, 1)),
                                         np.array([[1.0], [2.0], [1.0]]), np.array([[1.0], [1.0], [0.0]])),
                              RefInput(np.full(n, 0.01 * k), np.full(n, 0.5), np.array([1.0, 0.0, 0.0])),
                              np.zeros(n, bool), np.zeros(n, bool), np.full(n, k == 0), np.zeros(n, bool))
        st, out = core.step(cfg, st, inp, 0.005)
        for i in range(n):
            one = one_car_inputs(inp, i)
            sts[i], o1 = core.step(cfgs[i], sts[i], one, 0.005)
            assert o1.torque_left_nm[0] == out.torque_left_nm[i] and o1.torque_right_nm[0] == out.torque_right_nm[i]
            np.testing.assert_array_equal(o1.desired[0], out.desired[i])
    assert np.any(out.torque_left_nm != 0)


def test_core_state_reads_by_field_name_and_names_the_fields_it_has():
    st = core.init_state(np.array([0.0, 1.5]))
    assert st.x_m.tolist() == [0.0, 1.5] and st.obs_x_m.tolist() == [0.0, 1.5] and len(st) == 2
    assert st.mode.tolist() == [int(core.Mode.STANDBY)] * 2 and st.csi_w.shape == (2, 4)
    with pytest.raises(AttributeError, match="no field 'pitch'.*pitch_rad"):
        st.pitch
