"""The nonlinear plant: falling, RK4 accuracy against solve_ivp, seeded noise, encoder quantisation."""
from __future__ import annotations

import math

import numpy as np
import pytest
import scipy.integrate

from firmware_py.model import model_from_params
from firmware_py.tracking import lqr_gain
from sim_plant.params import load_car_params
from sim_plant.physics import NSTATE, pack_fleet, rk4_advance
from sim_plant.plant import Plant


@pytest.fixture(scope="module")
def car():
    return load_car_params()


def test_big_constant_torque_falls_and_stays_frozen(car):
    pl = Plant.uniform(car, np.array([0.0, 1.0]), seed=1, noise=False, plant_hz=1000, control_hz=200)
    big = np.array([car.torque_max_nm, 0.0])  # car 0 gets full torque on both wheels, car 1 none
    fell_at = None
    for k in range(400):
        pl.advance(big, big)
        if pl.fallen[0] and fell_at is None:
            fell_at = k
            frozen = pl.state[0].copy()
    assert fell_at is not None and fell_at < 200
    assert pl.fallen[0]
    # torque forward pitches the body back: it fell backwards, lies at -pi/2, at rest
    assert frozen[2] == pytest.approx(-math.pi / 2)
    assert frozen[1] == 0.0 and frozen[3] == 0.0 and frozen[6] == 0.0 and frozen[7] == 0.0
    np.testing.assert_array_equal(pl.state[0], frozen)   # frozen ever after, torque or not
    assert pl.truth()["fallen"][0]
    # the car with no torque (upright, at rest, noise-free) is an equilibrium and did not fall
    assert not pl.fallen[1]
    np.testing.assert_array_equal(pl.state[1], [1.0, 0, 0, 0, 0, 0, 0, 0])
    # falling the other way too, and a fallen car never gets up
    pl2 = Plant.uniform(car, np.zeros(1), seed=1, noise=False, plant_hz=1000, control_hz=200)
    for _ in range(300):
        pl2.advance(-big[:1], -big[:1])
    assert pl2.fallen[0] and pl2.state[0, 2] == pytest.approx(math.pi / 2)
    pl2.advance(big[:1], big[:1])
    assert pl2.fallen[0] and pl2.state[0, 2] == pytest.approx(math.pi / 2)


def _rhs(car, tgt_l, tgt_r):
    """The plant's equations written out independently from the physics module's docstring."""
    r, M, l = car.wheel_radius_m, car.body_mass_kg, car.com_height_m
    a = M + 2 * car.wheel_mass_kg + 2 * car.wheel_inertia_kg_m2 / r ** 2
    b = M * l
    c = car.body_inertia_kg_m2 + M * l ** 2
    d = M * car.gravity_m_s2 * l
    W = car.track_width_m
    J = car.yaw_inertia_kg_m2 + 2 * (car.wheel_mass_kg + car.wheel_inertia_kg_m2 / r ** 2) * (W / 2) ** 2

    def f(t, s):
        x, v, psi, dpsi, yaw, dyaw, tl, tr = s
        tau = tl + tr - 2 * car.friction_nm_s_rad * (v / r - dpsi)
        Mm = np.array([[a, b * math.cos(psi)], [b * math.cos(psi), c]])
        rhs = np.array([b * math.sin(psi) * dpsi ** 2 + tau / r, d * math.sin(psi) - tau])
        xdd, pdd = np.linalg.solve(Mm, rhs)
        ydd = W / (2 * r) * (tr - tl) / J
        return [v, xdd, dpsi, pdd, dyaw, ydd, (tgt_l - tl) / car.current_lag_s, (tgt_r - tr) / car.current_lag_s]

    return f


DT_LOOP = 1e-3
S0 = np.array([0.2, 0.0, 0.08, -0.3, 0.05, 0.0, 0.0, 0.0])


def _feedback(car):
    m = model_from_params(car)
    K = lqr_gain(m.A, m.B, (100.0, 100.0, 10.0, 1.0), 10.0, DT_LOOP)

    def command(s):
        u = -float(K @ s[0:4])
        dyaw = -(0.05 * s[4] + 0.02 * s[5])
        return 0.5 * (u - dyaw), 0.5 * (u + dyaw)

    return command


@pytest.fixture(scope="module")
def ivp_reference(car):
    """Fixed LQR state feedback sampled every 1 ms (zero-order hold), integrated by solve_ivp on each interval."""
    command = _feedback(car)
    gl, gr, tmax = 1.0, 1.0 + car.gain_mismatch, car.torque_max_nm
    ref = S0.copy()
    traj = [ref.copy()]
    for _ in range(int(2.0 / DT_LOOP)):
        cl, cr = command(ref)
        tl, tr = min(max(cl * gl, -tmax), tmax), min(max(cr * gr, -tmax), tmax)
        sol = scipy.integrate.solve_ivp(_rhs(car, tl, tr), (0.0, DT_LOOP), ref, method="DOP853", rtol=1e-9,
                                        atol=1e-12)
        assert sol.success
        ref = sol.y[:, -1]
        traj.append(ref.copy())
    return np.array(traj)


def _rk4_errors(car, ref, nsub):
    """The plant's RK4 (nsub steps per 1 ms) under the same feedback: max abs error of each state vs ``ref``."""
    command = _feedback(car)
    pp = pack_fleet([car])
    rk = S0.reshape(1, NSTATE).copy()
    fallen = np.zeros(1, dtype=np.bool_)
    err = np.zeros(NSTATE)
    for k in range(1, len(ref)):
        cl, cr = command(rk[0])
        rk4_advance(rk, fallen, np.array([cl]), np.array([cr]), pp, DT_LOOP / nsub, nsub)
        err = np.maximum(err, np.abs(rk[0] - ref[k]))
    assert not fallen[0]
    return err, rk[0]


def test_rk4_closed_loop_converges_to_solve_ivp_at_fourth_order(car, ivp_reference):
    ref = ivp_reference
    assert abs(ref[:, 2]).max() >= 0.08 and abs(ref[-1, 2]) < 0.02   # the loop is doing something, and stable
    e = {n: _rk4_errors(car, ref, n)[0][:6].max() for n in (1, 2, 4, 8)}
    # RK4: halving the step cuts the error ~16x
    assert e[1] / e[2] > 12 and e[2] / e[4] > 12 and e[4] / e[8] > 12, e
    assert e[8] < 1e-6, e          # at 8 kHz the plant matches solve_ivp to 1e-6 over 2 s
    assert e[1] < 1e-4, e          # at 1 kHz: ~2e-5 rad/s on the pitch rate (see the xfail below)


def test_rk4_at_1khz_matches_solve_ivp(car, ivp_reference):
    """At the plant rate the motor lag is exact and RK4 carries the mechanics: positions within 1e-6 m,
    angles within 1e-6 rad and rates within 1e-4 over 2 s of closed loop."""
    err, _ = _rk4_errors(car, ivp_reference, 1)
    assert err[0] < 1e-6 and err[2] < 1e-6 and err[4] < 1e-6, err   # x, pitch, yaw
    assert err[1] < 1e-4 and err[3] < 1e-4 and err[5] < 1e-4, err   # speed, pitch rate, yaw rate


def test_same_seed_same_noise_different_seed_different(car):
    def draw(seed):
        pl = Plant.uniform(car, np.array([0.0, 0.5, 1.0]), seed=seed, noise=True, plant_hz=1000, control_hz=200)
        out = []
        for _ in range(20):
            s = pl.sample()
            out.append(np.concatenate([s.gyro_pitch_rad_s, s.gyro_yaw_rad_s, s.accel_x_m_s2, s.accel_z_m_s2]))
            pl.advance(np.zeros(3), np.zeros(3))
        return np.array(out), pl.gyro_bias.copy()

    a, ba = draw(1)
    b, bb = draw(1)
    c, bc = draw(2)
    np.testing.assert_array_equal(a, b)
    np.testing.assert_array_equal(ba, bb)
    assert not np.array_equal(a, c) and not np.array_equal(ba, bc)
    # there is noise at all (consecutive samples of a car at rest differ), with the configured size
    assert np.std(np.diff(a[:, 0])) > 0
    assert np.all(np.abs(ba) <= car.gyro_bias_rad_s)
    # noise off: no bias and no noise
    pl = Plant.uniform(car, np.zeros(1), seed=1, noise=False, plant_hz=1000, control_hz=200)
    s = pl.sample()
    assert s.gyro_pitch_rad_s[0] == 0.0 and s.accel_x_m_s2[0] == 0.0
    assert s.accel_z_m_s2[0] == pytest.approx(car.gravity_m_s2)


def test_encoder_counts_integer_and_floor_of_rotation(car):
    pl = Plant.uniform(car, np.array([0.3, -2.0, 5.0, 0.0]), seed=3, noise=True, plant_hz=1000, control_hz=200)
    rng = np.random.default_rng(5)
    k = car.counts_per_rev / (2 * math.pi)
    for trial in range(50):
        pl.state[:, 0] = pl.x0_m + rng.uniform(-3, 3, 4)
        pl.state[:, 2] = rng.uniform(-0.3, 0.3, 4)
        pl.state[:, 4] = rng.uniform(-1, 1, 4)
        enc = pl.sample().enc_counts
        assert enc.dtype.kind == "i" and enc.shape == (4, 2)
        for i in range(4):
            x, psi, yaw = pl.state[i, 0] - pl.x0_m[i], pl.state[i, 2], pl.state[i, 4]
            rot_l = (x - 0.5 * car.track_width_m * yaw) / car.wheel_radius_m - psi
            rot_r = (x + 0.5 * car.track_width_m * yaw) / car.wheel_radius_m - psi
            assert enc[i, 0] == math.floor(rot_l * k) and enc[i, 1] == math.floor(rot_r * k)
    # at the start (x = x0, upright) the count is 0, and one count is 2 pi / CPR of wheel rotation
    pl = Plant.uniform(car, np.array([1.0]), seed=3, noise=False, plant_hz=1000, control_hz=200)
    assert pl.sample().enc_counts.tolist() == [[0, 0]]
    pl.state[0, 0] = 1.0 + car.wheel_radius_m * 2 * math.pi / car.counts_per_rev * 10.5
    assert pl.sample().enc_counts.tolist() == [[10, 10]]


def _sample_reference(pl: Plant, w: np.ndarray | None) -> tuple[np.ndarray, ...]:
    """The sensor model written out with numpy (the kernel's specification): gyro = rate + bias + noise,
    accel = specific force + noise, encoders = floor of the wheel angle relative to the body in counts."""
    from sim_plant.physics import specific_force

    c, s = pl.cars[0], pl.state   # a uniform fleet
    f = np.empty((pl.n, 2))
    specific_force(s, pl.fallen, pl.pp, f)
    ng = np.zeros((pl.n, 2)) if w is None else w[:, 0:2] * c.gyro_noise_rad_s
    na = np.zeros((pl.n, 2)) if w is None else w[:, 2:4] * c.accel_noise_m_s2
    half_w, k = 0.5 * c.track_width_m, c.counts_per_rev / (2.0 * np.pi)
    phi_l = (s[:, 0] - pl.x0_m - half_w * s[:, 4]) / c.wheel_radius_m - s[:, 2]
    phi_r = (s[:, 0] - pl.x0_m + half_w * s[:, 4]) / c.wheel_radius_m - s[:, 2]
    enc = np.stack([np.floor(phi_l * k), np.floor(phi_r * k)], axis=1).astype(np.int64)
    return (s[:, 3] + pl.gyro_bias[:, 0] + ng[:, 0], s[:, 5] + pl.gyro_bias[:, 1] + ng[:, 1], f[:, 0] + na[:, 0],
            f[:, 1] + na[:, 1], enc)


@pytest.mark.parametrize("noise", [False, True])
def test_compiled_sensor_sample_equals_the_numpy_model_bit_for_bit(car, noise):
    """Plant.sample runs one compiled kernel; on random states (some cars fallen, wheels far from the start,
    negative angles) it gives exactly what the sensor model written with numpy gives, noise draws included."""
    rng = np.random.default_rng(3)
    pl = Plant.uniform(car, np.array([0.0, 0.5, -1.0, 2.0, 7.5]), seed=11, noise=noise, plant_hz=1000, control_hz=200)
    for _ in range(50):
        pl.state[:] = rng.normal(0.0, [5.0, 1.0, 0.4, 2.0, 3.0, 1.0, 0.5, 0.5], size=pl.state.shape)
        pl.fallen[:] = rng.random(pl.n) < 0.3
        twin = np.random.Generator(np.random.PCG64(0))
        twin.bit_generator.state = pl.rng.bit_generator.state      # the draws sample() is about to make
        w = twin.standard_normal((pl.n, 4)) if noise else None
        got = pl.sample()
        want = _sample_reference(pl, w)
        for g, e, name in zip((got.gyro_pitch_rad_s, got.gyro_yaw_rad_s, got.accel_x_m_s2, got.accel_z_m_s2,
                               got.enc_counts), want, ("gyro pitch", "gyro yaw", "accel x", "accel z", "encoders")):
            assert g.dtype == e.dtype and np.array_equal(g, e), name


def test_real_time_plant_applies_each_command_from_the_substep_after_its_receive_time(tmp_path) -> None:
    """``PlantNodes.advance_received`` integrates a period after the fact from the commands' receive
    times: a command received 2.5 substeps into the period acts from substep 3, the next from where it
    was received, one received after the period from the next period on. Bit-exact against integrating
    piece by piece."""
    from hal.bus import CanConfig, open_bus
    from hal.car_io import PlantBusIO
    from hal.frames import MotorCommand
    from sim_plant.plant_process import PlantNodes
    from tests.sitl_helpers import one_car
    from base.config import load_scenario

    sc = load_scenario(one_car(tmp_path, "live"))
    node = sc.robots[0].node_id
    bus = open_bus(CanConfig("virtual", f"received-{id(tmp_path)}"))   # the drivers' status goes out on it
    nodes = PlantNodes(sc, PlantBusIO(bus, [node]))   # the commands are handed in, as the bus would
    p = nodes.plant
    assert p.nsub == 5
    nodes.k = 1
    sub, t0 = 0.001, 1000.0
    fallen = np.zeros(1, dtype=np.bool_)

    def torques(*lr: float) -> tuple[np.ndarray, np.ndarray]:
        return np.array([lr[0]]), np.array([lr[1]])

    before = p.state.copy()
    nodes.advance_received(t0, sub, [(MotorCommand(node, 0.3, 0.2, True), t0 + 2.5 * sub),
                                     (MotorCommand(node, -0.1, 0.1, True), t0 + 3.9 * sub),
                                     (MotorCommand(node, 0.05, 0.05, True), t0 + 5.2 * sub)], t0 + 5.3 * sub)
    want = before.copy()
    for n, (tl, tr) in ((3, (0.0, 0.0)), (1, (0.3, 0.2)), (1, (-0.1, 0.1))):
        rk4_advance(want, fallen, *torques(tl, tr), p.pp, p.dt_plant, n)
    np.testing.assert_array_equal(p.state, want)
    d = nodes.drivers[0]
    assert (d.torque_left_nm, d.torque_right_nm) == (0.05, 0.05)   # held into the next period
    assert d.last_rx_s == pytest.approx(nodes.dt + 5 * p.dt_plant)  # when it acts, on the plant's clock
    assert nodes.k == 2 and p.steps == 1
    # one substep off is a different trajectory: the test can tell
    late = before.copy()
    for n, (tl, tr) in ((4, (0.0, 0.0)), (1, (0.3, 0.2))):
        rk4_advance(late, fallen, *torques(tl, tr), p.pp, p.dt_plant, n)
    assert not np.array_equal(want, late)
    # a period without commands: the held torque throughout
    mid = p.state.copy()
    nodes.advance_received(t0 + 5 * sub, sub, [], t0 + 10.2 * sub)
    rk4_advance(mid, fallen, *torques(0.05, 0.05), p.pp, p.dt_plant, 5)
    np.testing.assert_array_equal(p.state, mid)
    assert nodes.off_clock_commands == 0
    # a receive time on another clock (an interface's own, seconds since it powered up): from the next period
    held = p.state.copy()
    nodes.advance_received(t0 + 10 * sub, sub, [(MotorCommand(node, 0.4, 0.4, True), 12.5)], t0 + 15.2 * sub)
    rk4_advance(held, fallen, *torques(0.05, 0.05), p.pp, p.dt_plant, 5)
    np.testing.assert_array_equal(p.state, held)
    assert nodes.off_clock_commands == 1 and nodes.drivers[0].torque_left_nm == 0.4
    # ... or one stamped after it was taken from the bus; but not one that came in while the plant was
    # late (here 20 substeps into a period it integrates only now): that one acts from the next period
    later = p.state.copy()
    nodes.advance_received(t0 + 15 * sub, sub, [(MotorCommand(node, 0.1, 0.1, True), t0 + 35 * sub),
                                                (MotorCommand(node, 0.2, 0.2, True), t0 + 45 * sub)], t0 + 40 * sub)
    rk4_advance(later, fallen, *torques(0.4, 0.4), p.pp, p.dt_plant, 5)
    np.testing.assert_array_equal(p.state, later)
    assert nodes.off_clock_commands == 2 and nodes.drivers[0].torque_left_nm == 0.2
    bus.close()
