"""Shaping of the desired signal: speed, acceleration and jerk limits; convergence to a ramp."""
from __future__ import annotations

import functools

import numpy as np
import pytest
from hypothesis import given, settings, strategies as st

from firmware_py.records import CONFIG, STATE
from firmware_py.shaping import shape_car

DT = 0.005
LIM = dict(v_max_m_s=1.5, a_max_m_s2=0.8, j_max_m_s3=4.0, wn_rad_s=2.0)  # the scenario defaults
finite = dict(allow_nan=False, allow_infinity=False)

# a target script: segments (duration steps, x_hat jump, v_hat), i.e. an observer output that jumps
segment = st.tuples(st.integers(1, 300), st.floats(-20, 20, **finite), st.floats(-3, 3, **finite))


@functools.lru_cache(maxsize=8)
def _params(*limits):
    p = np.zeros(1, CONFIG)[0]
    p["dt_s"], p["v_max_m_s"], p["a_max_m_s2"], p["j_max_m_s3"], p["shaper_wn_rad_s"] = limits
    return p


def shaper_step(x_s, v_s, a_s, x_hat, v_hat, dt, *, v_max_m_s, a_max_m_s2, j_max_m_s3, wn_rad_s):
    """The compiled shaper the core runs, car by car on state records; returns the new (x_s, v_s, a_s)."""
    p = _params(dt, v_max_m_s, a_max_m_s2, j_max_m_s3, wn_rad_s)
    s = np.zeros(len(x_s), STATE)
    s["shp_x_m"], s["shp_v_m_s"], s["shp_a_m_s2"], s["obs_x_m"], s["obs_v_m_s"] = x_s, v_s, a_s, x_hat, v_hat
    for i in range(len(s)):
        shape_car(p, s[i])
    return s["shp_x_m"].copy(), s["shp_v_m_s"].copy(), s["shp_a_m_s2"].copy()


def run(segments, lim, n_cars=1):
    x_s = np.zeros(n_cars)
    v_s = np.zeros(n_cars)
    a_s = np.zeros(n_cars)
    x_hat = np.zeros(n_cars)
    rec = []
    for steps, jump, v_hat in segments:
        x_hat = x_hat + jump
        for _ in range(steps):
            x_hat = x_hat + v_hat * DT
            x_new, v_new, a_new = shaper_step(x_s, v_s, a_s, x_hat, np.full(n_cars, v_hat), DT, **lim)
            rec.append((v_new.copy(), a_new.copy(), (a_new - a_s).copy()))
            x_s, v_s, a_s = x_new, v_new, a_new
    return rec


def _check(rec, lim):
    eps = 1e-12
    for v, a, da in rec:
        assert np.all(np.abs(v) <= lim["v_max_m_s"] + eps), v
        assert np.all(np.abs(a) <= lim["a_max_m_s2"] + eps), a
        assert np.all(np.abs(da) <= lim["j_max_m_s3"] * DT + eps), da


@settings(database=None, max_examples=60, deadline=None)
@given(st.lists(segment, min_size=1, max_size=8))
def test_limits_hold_for_random_targets_default_limits(segments):
    _check(run(segments, LIM), LIM)


@settings(database=None, max_examples=60, deadline=None)
@given(st.lists(segment, min_size=1, max_size=6), st.floats(0.2, 3.0), st.floats(0.2, 3.0), st.floats(0.5, 4.0))
def test_limits_hold_for_random_targets_and_limits(segments, v_max, a_max, wn):
    # jerk limit at least 2 wn a_max: the follower's own jerk then never exceeds it (see the next test)
    lim = dict(v_max_m_s=v_max, a_max_m_s2=a_max, j_max_m_s3=2.0 * wn * a_max * 1.01, wn_rad_s=wn)
    _check(run(segments, lim), lim)


@pytest.mark.parametrize("lim", [dict(v_max_m_s=1.0, a_max_m_s2=0.8, j_max_m_s3=0.5, wn_rad_s=4.0),
                                 dict(v_max_m_s=0.5, a_max_m_s2=2.0, j_max_m_s3=1.0, wn_rad_s=3.0)])
def test_speed_limit_holds_with_a_tight_jerk_limit(lim):
    """j_max small against a_max and wn: a can only fall at j_max, so the shaper must start lowering it early
    (the first case used to reach 1.54 m/s with v_max = 1)."""
    rec = run([(2000, 50.0, 0.0), (2000, -100.0, 0.0)], lim)  # far targets: accelerate to v_max, cruise, reverse
    _check(rec, lim)
    v = np.array([r[0][0] for r in rec])
    assert v.max() > 0.99 * lim["v_max_m_s"] and v.min() < -0.99 * lim["v_max_m_s"]  # it does reach the limit


@settings(database=None, max_examples=60, deadline=None)
@given(st.lists(segment, min_size=1, max_size=6), st.floats(0.2, 3.0), st.floats(0.2, 3.0), st.floats(0.2, 10.0),
       st.floats(0.5, 4.0))
def test_limits_hold_for_any_limits(segments, v_max, a_max, j_max, wn):
    lim = dict(v_max_m_s=v_max, a_max_m_s2=a_max, j_max_m_s3=j_max, wn_rad_s=wn)
    _check(run(segments, lim), lim)


@pytest.mark.parametrize("v_hat,x0", [(0.5, 1.0), (-0.5, 3.0), (1.0, -2.0), (0.0, 2.0)])
def test_converges_to_ramp_target(v_hat, x0):
    x_s, v_s, a_s = np.zeros(1), np.zeros(1), np.zeros(1)
    errs = []
    T = 40.0
    for k in range(int(T / DT)):
        # target and shaper state both at t_k; the step gives the shaper state at t_{k+1}
        x_hat = np.array([x0 + v_hat * k * DT])
        x_s, v_s, a_s = shaper_step(x_s, v_s, a_s, x_hat, np.array([v_hat]), DT, **LIM)
        errs.append(abs(x0 + v_hat * (k + 1) * DT - x_s[0]))
    assert errs[0] > 0.5                  # starts far away
    assert errs[-1] < 1e-6                # position error vanishes
    assert v_s[0] == pytest.approx(v_hat, abs=1e-6)
    assert abs(a_s[0]) < 1e-5
    assert max(errs[len(errs) // 2:]) < 1e-3   # settled for the whole second half


def test_vectorised_matches_single_car():
    segs = [(200, 3.0, 0.5), (100, -2.0, -0.5)]
    r1 = run(segs, LIM, 1)
    r3 = run(segs, LIM, 3)
    for (v1, a1, _), (v3, a3, _) in zip(r1, r3):
        assert np.all(v3 == v1[0]) and np.all(a3 == a1[0])
