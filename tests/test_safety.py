"""The safety state machine, alone and inside the full core."""
from __future__ import annotations

import numpy as np
import pytest

from firmware_py import core
from firmware_py.observers import Neighbours, RefInput
from firmware_py.records import CONFIG, INPUT, STATE
from firmware_py.safety import FaultCause, Mode, safety_car
from sim_plant.params import load_car_params
from base.config import parse_scenario

LIMIT = 0.6
TIMEOUT = 3
S, B, F = int(Mode.STANDBY), int(Mode.BALANCING), int(Mode.FAULT)


def _params(limit: float = LIMIT, timeout: int = TIMEOUT):
    p = np.zeros(1, CONFIG)[0]
    p["fault_pitch_rad"], p["sensor_timeout_periods"] = limit, timeout
    return p


P = _params()


def step(mode, cause=0, missed=0, *, pitch=0.0, valid=True, bus_off=False, driver=False, arm=False, disarm=False):
    """One period of the compiled state machine the core runs, on one car's records."""
    s, m = np.zeros(1, STATE)[0], np.zeros(1, INPUT)[0]
    s["mode"], s["cause"], s["missed"], s["pitch_rad"] = mode, cause, missed, pitch
    m["sensors_valid"], m["bus_off"], m["driver_fault"], m["arm"], m["disarm"] = valid, bus_off, driver, arm, disarm
    safety_car(P, s, m)
    return int(s["mode"]), int(s["cause"]), int(s["missed"])


def test_standby_to_balancing_on_arm():
    assert step(S) == (S, 0, 0)
    assert step(S, arm=True) == (B, 0, 0)


def test_balancing_stays_without_events():
    assert step(B, pitch=LIMIT - 1e-6) == (B, 0, 0)


@pytest.mark.parametrize("pitch", [LIMIT + 1e-6, -(LIMIT + 1e-6), 1.0])
def test_pitch_limit_faults(pitch):
    assert step(B, pitch=pitch) == (F, int(FaultCause.PITCH_LIMIT), 0)


def test_sensor_timeout_after_three_missing_periods_not_two():
    m, c, ms = B, 0, 0
    for k in range(1, 3):
        m, c, ms = step(m, c, ms, valid=False)
        assert (m, ms) == (B, k), f"faulted after {k} missing periods"
    m, c, ms = step(m, c, ms, valid=False)
    assert (m, c, ms) == (F, int(FaultCause.SENSOR_TIMEOUT), 3)


def test_missed_count_resets_on_valid_frame():
    m, c, ms = step(B, 0, 2, valid=True)
    assert (m, ms) == (B, 0)
    m, c, ms = step(m, c, ms, valid=False)
    assert (m, ms) == (B, 1)


def test_bus_off_and_driver_fault():
    assert step(B, bus_off=True) == (F, int(FaultCause.BUS_OFF), 0)
    assert step(B, driver=True) == (F, int(FaultCause.DRIVER_FAULT), 0)
    m, c, _ = step(B, bus_off=True, driver=True, pitch=1.0)
    assert m == F and c == int(FaultCause.BUS_OFF | FaultCause.DRIVER_FAULT | FaultCause.PITCH_LIMIT)


def test_fault_stays_fault_without_arm():
    cause = int(FaultCause.PITCH_LIMIT)
    m, c, ms = F, cause, 0
    for _ in range(10):
        m, c, ms = step(m, c, ms)
        assert (m, c) == (F, cause)
    # disarm does not leave FAULT either
    assert step(F, cause, disarm=True)[0] == F


@pytest.mark.parametrize("kw,cause", [({"pitch": 1.0}, FaultCause.PITCH_LIMIT), ({"bus_off": True}, FaultCause.BUS_OFF),
                                      ({"driver": True}, FaultCause.DRIVER_FAULT)])
def test_arm_refused_while_cause_persists_accepted_after(kw, cause):
    m, c, ms = step(B, **kw)
    assert (m, c) == (F, int(cause))
    m, c, ms = step(m, c, ms, arm=True, **kw)
    assert (m, c) == (F, int(cause))             # refused: cause still there
    m, c, ms = step(m, c, ms, arm=True)
    assert (m, c) == (B, 0)                      # accepted once it cleared; cause cleared


def test_arm_refused_during_sensor_timeout():
    m, c, ms = F, int(FaultCause.SENSOR_TIMEOUT), 3
    m, c, ms = step(m, c, ms, valid=False, arm=True)
    assert m == F and ms == 4
    m, c, ms = step(m, c, ms, valid=True, arm=True)
    assert (m, c, ms) == (B, 0, 0)
    # STANDBY with a driver fault cannot arm either
    assert step(S, driver=True, arm=True)[0] == S


def test_disarm_to_standby():
    assert step(B, disarm=True) == (S, 0, 0)
    assert step(S, disarm=True) == (S, 0, 0)


def test_cars_are_independent():
    """Cars stepped one after another on one array keep their own modes (nothing carried between them)."""
    s, m = np.zeros(4, STATE), np.zeros(4, INPUT)
    s["mode"], s["cause"], s["pitch_rad"] = [S, B, B, F], [0, 0, 0, 1], [0.0, 0.0, 1.0, 0.0]
    m["sensors_valid"], m["arm"] = True, [True, False, False, True]
    for i in range(4):
        safety_car(P, s[i], m[i])
    np.testing.assert_array_equal(s["mode"], [B, B, F, B])
    np.testing.assert_array_equal(s["cause"], [0, 0, 1, 0])


# ------------------------------------------------------------------ through the full core
SCEN = {"name": "t", "duration": 1.0, "observer": "first_order",
        "topology": {"directed": False, "edges": [["A", "B"]], "reference_to": ["A", "B"]},
        "robots": [{"id": "A", "offset": 0.0, "x0": 0.0}, {"id": "B", "offset": 1.0, "x0": 0.0}],
        "reference": {"velocity": [[0.0, 0.5]]}}


def test_core_torque_exactly_zero_unless_balancing():
    sc = parse_scenario(SCEN)
    cfg = core.make_config(sc, load_car_params())
    n = 2
    st = core.init_state(np.zeros(n))
    rng = np.random.default_rng(0)
    f = np.zeros(n, bool)
    seen = set()
    # an event script: (arm, disarm, pitch-ish gyro, valid, bus_off, driver) per step
    for k in range(400):
        arm = np.array([k in (5, 100, 250, 300), k in (5, 150, 300)])
        disarm = np.array([k == 60, k == 200])
        valid = np.array([not (120 <= k < 126), True])
        bus_off = np.array([False, 210 <= k < 260])
        driver = np.array([270 <= k < 280, False])
        # a large gyro rate makes a fast tilt estimate for car B between steps 160 and 200 (pitch fault)
        gyro = np.array([0.0, 40.0 if 160 <= k < 200 else 0.0]) + rng.normal(0, 0.01, n)
        inp = core.CoreInputs(gyro, np.zeros(n), rng.normal(0, 0.05, n), np.full(n, 9.81) + rng.normal(0, 0.05, n),
                              rng.integers(-50, 50, (n, 2)), valid,
                              Neighbours(np.zeros((n, 1)), np.zeros((n, 1)), np.array([[1.0], [0.0]]),
                                         np.ones((n, 1))),
                              RefInput(np.full(n, 0.5 * k * 0.005), np.full(n, 0.5), np.ones(n)),
                              bus_off, driver, arm, disarm)
        st, out = core.step(cfg, st, inp, 0.005)
        for i in range(n):
            seen.add(int(out.mode[i]))
            if out.mode[i] != Mode.BALANCING:
                assert out.torque_left_nm[i] == 0.0 and out.torque_right_nm[i] == 0.0, (k, i)
                assert not out.enable[i] and not out.saturated[i]
            else:
                assert out.enable[i]
    assert seen == {S, B, F}  # every mode was visited
    # and torque is not trivially zero while balancing: check it was nonzero at some point
    # (run again: a balancing car off its desired position commands torque)
    st = core.init_state(np.zeros(n))
    inp = core.CoreInputs(np.zeros(n), np.zeros(n), np.zeros(n), np.full(n, 9.81), np.zeros((n, 2), np.int64),
                          np.ones(n, bool), Neighbours.none(n), RefInput(np.full(n, 1.0), np.zeros(n), np.ones(n)),
                          f, f, np.ones(n, bool), f)
    st, out = core.step(cfg, st, inp, 0.005)
    st, out = core.step(cfg, st, replace_arm(inp), 0.005)
    assert np.all(out.mode == B) and np.all(np.abs(out.torque_left_nm) > 0)


def replace_arm(inp):
    from dataclasses import replace
    return replace(inp, arm=np.zeros_like(inp.arm))


def test_describe_causes_names_every_set_flag():
    from firmware_py.safety import FaultCause, describe_causes

    assert describe_causes(0) == "none"
    assert describe_causes(int(FaultCause.SENSOR_TIMEOUT)) == "sensor_timeout"
    assert describe_causes(int(FaultCause.PITCH_LIMIT | FaultCause.BUS_OFF)) == "pitch_limit+bus_off"
