"""State estimation: pitch/bias Kalman filter, encoder unwrapping, speed from the encoders."""
from __future__ import annotations

import numpy as np
import pytest

from firmware_py import core
from firmware_py.estimator import EstimatorParams, estimate_car, write_params
from firmware_py.records import CONFIG, INPUT
from sim_plant.params import load_car_params

DT = 0.005
G = 9.81


class Params:
    """The estimator's CONFIG record for any step length (the core steps n periods after skipped cycles)."""

    def __init__(self, est: EstimatorParams) -> None:
        self.est, self.by_dt = est, {}

    def __call__(self, dt: float):
        if dt not in self.by_dt:
            p = np.zeros(1, CONFIG)[0]
            write_params(p, self.est)
            p["dt_s"] = dt
            self.by_dt[dt] = p
        return self.by_dt[dt]


@pytest.fixture(scope="module")
def params():
    car = load_car_params()
    return car, Params(EstimatorParams(car.wheel_radius_m, car.track_width_m, car.counts_per_rev))


def init_estimator(n, x0_m, raw_counts=None):
    """The core's start state; with ``raw_counts``, that reading has already set the encoders' zero."""
    s = core.init_state(np.asarray(x0_m, float)).a
    if raw_counts is not None:
        s["raw_left"], s["raw_right"], s["enc_seen"] = raw_counts[:, 0], raw_counts[:, 1], True
    return s


def estimator_step(p, s, x0_m, gyro_pitch, gyro_yaw, accel_x, accel_z, enc_raw, valid, dt, sensor_age_s=None):
    """The compiled estimator the core runs, car by car, on a copy of the state records ``s``."""
    s = s.copy()
    m = np.zeros(len(s), INPUT)
    m["gyro_pitch_rad_s"], m["gyro_yaw_rad_s"], m["accel_x_m_s2"], m["accel_z_m_s2"] = (gyro_pitch, gyro_yaw,
                                                                                        accel_x, accel_z)
    m["sensors_valid"], m["sensor_age_s"] = valid, 0.0 if sensor_age_s is None else sensor_age_s
    enc = np.ascontiguousarray(enc_raw, np.int64)
    assert np.array_equal(s["x0_m"], x0_m)
    for i in range(len(s)):
        estimate_car(p(dt), s[i], m[i], enc[i])
    return s


def counts(s):
    return np.stack([s["counts_left"], s["counts_right"]], axis=1)


def _wrap24(c):
    return ((np.asarray(c, dtype=np.int64) + (1 << 23)) % (1 << 24)) - (1 << 23)


@pytest.mark.parametrize("noise", [False, True])
def test_held_still_at_tilt_with_biased_gyro(params, noise):
    car, p = params
    tilt = np.array([0.1, -0.05, 0.0, 0.2])
    bias = np.array([0.01, -0.02, 0.015, -0.005])
    n = len(tilt)
    x0 = np.zeros(n)
    # the encoders read 0 at x0 upright (the plant's convention); held tilted, they read -tilt
    s = init_estimator(n, x0, raw_counts=np.zeros((n, 2), np.int64))
    rng = np.random.default_rng(7)
    k = car.counts_per_rev / (2 * np.pi)
    # held still: the wheels do not turn on the ground, so relative to the tilted body they read -tilt
    enc = np.stack([np.floor(-tilt * k), np.floor(-tilt * k)], axis=1).astype(np.int64)
    valid = np.ones(n, bool)
    for _ in range(int(60.0 / DT)):
        gn = rng.standard_normal(n) * 0.002 if noise else 0.0
        an = rng.standard_normal((2, n)) * 0.04 if noise else 0.0
        s = estimator_step(p, s, x0, bias + gn, np.zeros(n), -G * np.sin(tilt) + (an[0] if noise else 0),
                           G * np.cos(tilt) + (an[1] if noise else 0), enc, valid, DT)
    tol_p, tol_b = (2e-3, 1e-3) if noise else (1e-5, 1e-4)  # bias: within 1 % of 0.01 rad/s
    np.testing.assert_allclose(s["pitch_rad"], tilt, atol=tol_p)
    np.testing.assert_allclose(s["gyro_bias_rad_s"], bias, atol=tol_b)
    # and the position estimate stays at the (held) position, to within one encoder count of wheel travel
    np.testing.assert_allclose(s["x_m"], 0.0, atol=car.wheel_radius_m * 2 * np.pi / car.counts_per_rev + tol_p * car.wheel_radius_m)
    np.testing.assert_allclose(s["v_m_s"], 0.0, atol=1e-3)


def test_without_correction_the_bias_would_drift_the_pitch(params):
    # integrating a gyro with a 0.01 rad/s bias for 10 s gives 0.1 rad; the filter's pitch stays near 0
    car, p = params
    s = init_estimator(1, np.zeros(1))
    for _ in range(int(10.0 / DT)):
        s = estimator_step(p, s, np.zeros(1), np.array([0.01]), np.zeros(1), np.zeros(1), np.array([G]),
                           np.zeros((1, 2), np.int64), np.ones(1, bool), DT)
    assert abs(s["pitch_rad"][0]) < 0.01 < 0.1  # gyro integral would be 0.1 rad


@pytest.mark.parametrize("start", [(1 << 23) - 3000, -(1 << 23) + 3000])
def test_encoder_counts_unwrap_across_24bit_wrap(params, start):
    car, p = params
    n = 1
    direction = 1 if start > 0 else -1
    true0 = np.array([[start, start]], dtype=np.int64)
    s = init_estimator(n, np.zeros(n), raw_counts=_wrap24(true0))
    xs, wrapped = [], False
    for k in range(1, 601):
        true = true0 + direction * 10 * k       # 10 counts per step: crosses the wrap after 300 steps
        raw = _wrap24(true)
        wrapped |= bool(np.sign(raw[0, 0]) != np.sign(start))
        s = estimator_step(p, s, np.zeros(n), np.zeros(n), np.zeros(n), np.zeros(n), np.full(n, G), raw,
                           np.ones(n, bool), DT)
        np.testing.assert_array_equal(counts(s), true - true0)
        xs.append(s["x_m"][0])
    assert wrapped  # the raw counts really did wrap
    # position continuous: steps all of one sign and no jump near a full-scale count
    dx = np.diff(xs)
    step_m = 10 * 2 * np.pi / car.counts_per_rev * car.wheel_radius_m
    assert np.all(direction * dx > 0) and np.abs(dx).max() < 2 * step_m
    assert xs[-1] == pytest.approx(direction * 600 * step_m, rel=0.02)


def test_speed_estimate_of_constant_speed_ramp_converges(params):
    car, p = params
    v = 0.5
    n = 1
    s = init_estimator(n, np.zeros(n))
    k = car.counts_per_rev / (2 * np.pi) / car.wheel_radius_m
    for i in range(0, int(5.0 / DT) + 1):   # the first reading (i = 0, count 0) is the zero
        c = int(np.floor(v * i * DT * k))
        s = estimator_step(p, s, np.zeros(n), np.zeros(n), np.zeros(n), np.zeros(n), np.full(n, G),
                           np.array([[c, c]]), np.ones(n, bool), DT)
    assert s["v_m_s"][0] == pytest.approx(v, abs=0.01)
    assert s["x_m"][0] == pytest.approx(v * 5.0, abs=0.002)
    # the acceleration estimate has settled to ~0
    assert abs(s["a_m_s2"][0]) < 0.2


def test_invalid_sensors_only_predict(params):
    car, p = params
    s = init_estimator(2, np.zeros(2), raw_counts=np.zeros((2, 2), np.int64))
    s2 = estimator_step(p, s, np.zeros(2), np.array([5.0, 5.0]), np.zeros(2), np.array([3.0, 3.0]),
                        np.array([G, G]), np.array([[1000, 1000], [1000, 1000]]), np.array([True, False]), DT)
    assert s2["counts_left"][1] == 0 and s2["counts_left"][0] == 1000
    assert s2["pitch_rad"][1] == 0.0 and s2["pitch_rad"][0] != 0.0


# (found as a bug at 8f8a67a: the zero was count 0, not the first reading; fixed in cdaee77)
def test_first_encoder_reading_defines_the_zero(params):
    car, p = params
    s = init_estimator(1, np.array([2.0]))
    enc = np.array([[5000, 5000]])  # a car at rest whose encoders did not start at 0 (reboot, real hardware)
    for _ in range(10):
        s = estimator_step(p, s, np.array([2.0]), np.zeros(1), np.zeros(1), np.zeros(1), np.full(1, G), enc,
                           np.ones(1, bool), DT)
    assert s["x_m"][0] == pytest.approx(2.0, abs=1e-3)
    # travel after the zero is counted: 1560 more counts = one wheel turn
    for _ in range(400):
        s = estimator_step(p, s, np.array([2.0]), np.zeros(1), np.zeros(1), np.zeros(1), np.full(1, G),
                           enc + car.counts_per_rev, np.ones(1, bool), DT)
    assert s["x_m"][0] == pytest.approx(2.0 + 2 * np.pi * car.wheel_radius_m, abs=1e-3)


# (same bug through the core: init_state set the raw counts to 0; fixed in cdaee77)
def test_core_first_encoder_reading_is_the_zero():
    from firmware_py import core
    from firmware_py.observers import Neighbours, RefInput
    from base.config import parse_scenario
    sc = parse_scenario({"name": "t", "duration": 1.0, "robots": [{"id": "A", "x0": 2.0}]})
    cfg = core.make_config(sc, load_car_params())
    st = core.init_state(np.array([2.0]))
    f = np.zeros(1, bool)
    inp = core.CoreInputs(np.zeros(1), np.zeros(1), np.zeros(1), np.full(1, G), np.array([[5000, 5000]]),
                          np.ones(1, bool), Neighbours.none(1), RefInput(np.zeros(1), np.zeros(1), np.zeros(1)),
                          f, f, f, f)
    for _ in range(10):
        st, out = core.step(cfg, st, inp, 0.005)
    assert out.est_x_m[0] == pytest.approx(2.0, abs=1e-3)


def _ramp_run(params, events: dict[int, tuple[str, int]], v: float = 0.5, steps: int = 800):
    """Speed estimates [m/s] of a car at constant speed v, one sample per step of DT, with events:
    ``{i: ("skip", n)}`` steps n + 1 periods at once with sample i + n (cycles skipped), ``{i: ("stale", 0)}``
    uses sample i - 1 again at step i (this period's set is late: age one period), ``{i: ("early", 0)}``
    uses sample i + 1 at step i (a late cycle read the next set: age minus one period). Returns
    (estimates after each step, whether each step told the estimator the sample's age)."""
    car, p = params
    k = car.counts_per_rev / (2 * np.pi) / car.wheel_radius_m
    s = init_estimator(1, np.zeros(1))
    count = lambda i: int(np.floor(v * i * DT * k))  # noqa: E731
    out, i = [], 0
    z, g = np.zeros(1), np.full(1, G)
    while i < steps:
        kind, n = events.get(i, ("", 0))
        periods, sample, age = 1, i, 0.0
        if kind == "skip":
            periods, sample = n + 1, i + n
        elif kind == "stale":
            sample, age = i - 1, DT
        elif kind == "early":
            sample, age = i + 1, -DT
        c = count(sample)
        s = estimator_step(p, s, z, z, z, z, g, np.array([[c, c]]), np.ones(1, bool), periods * DT,
                           sensor_age_s=np.array([age]))
        i += periods
        out.append(float(s["v_m_s"][0]))
    return np.array(out)


@pytest.mark.parametrize("kind, n", [("skip", 1), ("skip", 3), ("skip", 13), ("stale", 0), ("early", 0)])
def test_a_skipped_cycle_or_a_stale_or_early_set_is_not_a_speed_change(params, kind, n):
    """Real time: after an overrun the next step integrates the skipped periods (dt = (n + 1) DT, the
    newest set); a set a period old or new comes with its age. The speed estimate stays at the car's
    speed. The same events stepped as one plain period (the firmware before this fix) jump it by
    ~0.03 m/s per period of travel read wrongly: that was a torque kick and a 0.05 m/s speed error."""
    v = 0.5
    at = 600                                          # after the filter has settled
    base = _ramp_run(params, {})
    ok = _ramp_run(params, {at: (kind, n)})
    settled = np.abs(base[at - 100:at] - v).max()     # encoder quantisation alone
    dev = np.abs(ok[at - 5:at + 60] - v).max()
    assert dev <= settled + 2e-3, (dev, settled)
    # the negative control: the same events without their time (dt = DT, age 0) do disturb the estimate
    car, p = params
    k = car.counts_per_rev / (2 * np.pi) / car.wheel_radius_m
    s = init_estimator(1, np.zeros(1))
    z, g, worst = np.zeros(1), np.full(1, G), 0.0
    shift = {"skip": n, "stale": -1, "early": 1}[kind]
    for i in range(at + 60):
        sample = i + (shift if i == at else 0) + (n if kind == "skip" and i > at else 0)
        c = int(np.floor(v * sample * DT * k))
        s = estimator_step(p, s, z, z, z, z, g, np.array([[c, c]]), np.ones(1, bool), DT)
        if i >= at:
            worst = max(worst, abs(float(s["v_m_s"][0]) - v))
    assert worst >= 0.02 * max(1, n), worst


@pytest.mark.parametrize("age_periods", [3, 8, 20])
def test_a_large_sensor_age_cannot_destabilise_the_estimate(params, age_periods):
    """A car at rest, the sensor age stuck at several periods (a lag count gone wrong): the speed estimate
    stays near 0. The age is clipped to 2 steps; unclipped, 8 periods grew it 1.3x per step (to inf in a
    real-time run)."""
    car, p = params
    s = init_estimator(1, np.zeros(1), raw_counts=np.zeros((1, 2), np.int64))
    s["v_m_s"] = 0.1                                      # kicked: 0.1 m/s while the wheels stand still
    z, g = np.zeros(1), np.full(1, G)
    for _ in range(400):
        s = estimator_step(p, s, z, z, z, z, g, np.zeros((1, 2), np.int64), np.ones(1, bool), DT,
                           sensor_age_s=np.array([age_periods * DT]))
    assert np.isfinite(s["v_m_s"][0]) and abs(s["v_m_s"][0]) < 0.01, s["v_m_s"][0]
