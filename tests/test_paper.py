"""The paper's six experiments on the nonlinear plant with sensor noise: every claim holds; runs are deterministic."""
from __future__ import annotations

import pathlib
import time

import numpy as np
import pytest

from firmware_py.safety import Mode
from tools.claims import PITCH_LIMIT_RAD, Series, compare, evaluate
from base.config import load_scenario, parse_scenario
from tools.simulate import run_simulation

pytestmark = pytest.mark.slow

ROOT = pathlib.Path(__file__).resolve().parent.parent
PAPER = ROOT / "scenarios" / "paper"
NAMES = ["position_sync", "speed_sync", "first_order_undirected", "first_order_directed",
         "second_order_undirected", "second_order_directed"]


def _series(res):
    return Series(res["t_s"], res["x_m"], res["v_m_s"], res["pitch_rad"], res["fallen"], res["saturated_fraction"])


@pytest.fixture(scope="module")
def runs():
    out = {}
    for name in NAMES:
        sc = load_scenario(PAPER / f"{name}.yaml")
        assert sc.noise  # sensor noise on
        out[name] = (sc, run_simulation(sc))
    return out


@pytest.mark.parametrize("name", NAMES)
def test_every_claim_holds(runs, name):
    sc, res = runs[name]
    claims = evaluate(sc, _series(res))
    bad = [(c.key, c.measured, c.limit) for c in claims if c.ok is False]
    assert not bad, bad
    keys = {c.key for c in claims}
    # the claims that must be judged are there (not vacuously empty)
    assert {"max_pitch", "fallen_cars", "torque_saturated_share"} <= keys
    assert sum(c.ok is True for c in claims) >= 4
    # the run covers the scenario, and the claims are measured on the true plant
    assert res["t_s"][-1] == pytest.approx(sc.duration_s - 1 / sc.rates.control_hz)
    assert not res["fallen"].any() and np.abs(res["pitch_rad"]).max() <= PITCH_LIMIT_RAD
    assert np.all(res["saturated_fraction"] <= 0.05)
    assert np.all(res["mode"][1:] == int(Mode.BALANCING))


def test_paper_specific_figures(runs):
    # undirected formations: the reported differences -4 / -2 / +2 m, within 0.05 m at the end
    for name in ("first_order_undirected", "second_order_undirected"):
        _, res = runs[name]
        x = res["x_m"][-1]
        np.testing.assert_allclose([x[0] - x[1], x[0] - x[2], x[1] - x[2]], [-4, -2, 2], atol=0.05)
        np.testing.assert_allclose(res["v_m_s"][-1], -0.5, atol=0.02)
    # second order, undirected: the formation already holds at t = 6 s
    sc, res = runs["second_order_undirected"]
    claims = {c.key: c for c in evaluate(sc, _series(res))}
    assert claims["formation_error_at_t=6_s"].ok is True
    # directed topologies: final speed error <= 0.02 m/s
    for name in ("first_order_directed", "second_order_directed"):
        sc, res = runs[name]
        claims = {c.key: c for c in evaluate(sc, _series(res))}
        assert claims["final_speed_error"].ok is True and claims["final_speed_error"].measured <= 0.02


def test_comparisons_hold(runs):
    cross = compare({n: (sc, _series(res)) for n, (sc, res) in runs.items()})
    keys = {c.key: c for c in cross}
    assert set(keys) == {"first_order_directed_worse", "second_order_directed_better"}
    assert all(c.ok is True for c in cross), [(c.key, c.measured) for c in cross]
    # and the comparison can fail: swapping the roles makes it say so
    swapped = {"first_order_directed": (runs["first_order_undirected"][0], _series(runs["first_order_undirected"][1])),
               "first_order_undirected": (runs["first_order_directed"][0], _series(runs["first_order_directed"][1]))}
    assert compare(swapped)[0].ok is False


def test_same_seed_bit_identical_other_seed_differs_claims_hold(runs):
    sc, first = runs["first_order_undirected"]
    again = run_simulation(sc)
    assert set(first) == set(again)
    for k in first:
        np.testing.assert_array_equal(first[k], again[k], err_msg=k)
    other = run_simulation(sc.with_overrides(seed=sc.seed + 41))
    # the noise differs: estimates and true trajectories are not identical
    assert not np.array_equal(first["est_pitch_rad"], other["est_pitch_rad"])
    assert not np.array_equal(first["x_m"], other["x_m"])
    claims = evaluate(sc, _series(other))
    assert all(c.ok is not False for c in claims), [(c.key, c.measured) for c in claims if c.ok is False]


def test_thousand_car_ring():
    n = 1000
    doc = {"name": "ring1000", "duration": 1.0, "seed": 3, "observer": "first_order",
           "topology": {"directed": False, "edges": [[f"R{i}", f"R{(i + 1) % n}"] for i in range(n)],
                        "reference_to": [f"R{i}" for i in range(n)]},
           "robots": [{"id": f"R{i}", "offset": -0.5 * i, "x0": -0.5 * i} for i in range(n)],
           "reference": {"velocity": [[0.0, 0.3]]}}
    sc = parse_scenario(doc, "ring1000")
    seen = {}

    def hook(k, t, plant, out):
        seen["max_pitch"] = max(seen.get("max_pitch", 0.0), float(np.abs(plant.state[:, 2]).max()))
        seen["mode"] = out.mode.copy()
        seen["v"] = plant.state[:, 1].copy()

    t0 = time.perf_counter()
    res = run_simulation(sc, record=False, on_step=hook)
    wall = time.perf_counter() - t0
    assert res["t_s"].size == 0                       # record=False keeps no history
    assert res["fallen"].shape == (n,) and not res["fallen"].any()
    assert seen["max_pitch"] < PITCH_LIMIT_RAD
    assert np.all(seen["mode"] == int(Mode.BALANCING))
    assert np.all(seen["v"] > 0.0)                    # every car is moving off with the reference
    assert wall < 30.0


def test_claims_can_fail(runs):
    """The judged claims are not vacuous: a fallen car, a tilt past 0.35 rad or a broken formation fails them."""
    sc, res = runs["first_order_undirected"]
    s = _series(res)
    bad = Series(s.t_s, s.x_m + np.where(s.t_s[:, None] > 30, np.array([0.0, 0.2, 0.0]), 0.0), s.v_m_s,
                 s.pitch_rad * 0 + 0.4, np.array([False, True, False]), s.saturated_fraction + 0.1)
    failed = {c.key for c in evaluate(sc, bad) if c.ok is False}
    assert {"max_pitch", "fallen_cars", "torque_saturated_share", "formation_error_last_1_s"} <= failed


@pytest.mark.slow
def test_pole_placement_also_balances_the_fleet():
    """``controller.method: place`` (default poles) keeps every car upright through the formation transient."""
    import yaml

    from base.config import parse_scenario

    doc = yaml.safe_load((ROOT / "scenarios" / "paper" / "first_order_undirected.yaml").read_text())
    doc["controller"] = {"method": "place"}
    doc["duration"] = 15.0
    res = run_simulation(parse_scenario(doc, "place.yaml"))
    assert not res["fallen"].any()
    assert np.abs(res["pitch_rad"]).max() < 0.35
