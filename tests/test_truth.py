"""The car it really is (issue 27): a plant whose cars differ from the ones their firmwares know."""
from __future__ import annotations

import json

import numpy as np
import pytest
import yaml

from base.config import parse_scenario
from base.errors import ConfigError
from firmware_py import core
from firmware_py.observers import Neighbours, RefInput
from tests.sitl_helpers import PAPER, bus_channel, cli, write_scenario
from tools.runlog import read_run
from tests.core_helpers import one_car_inputs



def _paper(name: str) -> dict:
    return yaml.safe_load((PAPER / f"{name}.yaml").read_text())


@pytest.mark.slow
def test_a_heavier_taller_truth_holds_the_formation_and_the_report_shows_it(tmp_path):
    """Mass +20 % and COM height +20 % in the plant only: the paper's first-order claims still hold,
    and the report lists both differences, per car, beside the model."""
    sc = write_scenario(tmp_path, "first_order_undirected", "heavier",
                        truth={"body_mass_kg": 0.9 * 1.2, "com_height_m": 0.07 * 1.2})
    r = cli("sim", sc, "--out", tmp_path / "run", "--no-figures", "--quiet", timeout=300)
    assert r.returncode == 0, r.stderr[-2000:]
    rep = cli("report", tmp_path / "run")
    assert rep.returncode == 0, rep.stdout + rep.stderr     # every claim holds
    lines = [ln.split() for ln in rep.stdout.splitlines() if ln.strip().startswith(("A ", "B ", "C "))]
    got = {(ln[0], ln[1]): ln[-2] for ln in lines if ln[1] in ("body_mass_kg", "com_height_m")}
    assert got == {(c, p): "+20.00" for c in "ABC" for p in ("body_mass_kg", "com_height_m")}, rep.stdout
    js = json.loads(cli("report", tmp_path / "run", "--json").stdout)
    rows = next(iter(js["model_vs_truth"].values()))
    assert {(x["robot"], x["parameter"]) for x in rows} == set(got)


@pytest.mark.slow
def test_a_run_without_truth_reports_no_difference(tmp_path):
    sc = write_scenario(tmp_path, "first_order_undirected", "nominal", duration=2.0)
    assert cli("sim", sc, "--out", tmp_path / "run", "--no-figures", "--quiet").returncode == 0
    rep = cli("report", tmp_path / "run")
    assert "(truth)" not in rep.stdout


# Three different cars, each firmware knowing its own (the plant simulates each car's own truth).
MIXED = [
    {"id": "A", "offset": 0.0, "x0": 0.0},
    {"id": "B", "offset": 4.0, "x0": 0.5, "car": {"body_mass_kg": 1.15, "com_height_m": 0.085,
                                                   "wheel_radius_m": 0.0345, "motor": {"torque_max_nm": 0.35}}},
    {"id": "C", "offset": 2.0, "x0": 1.0, "car": {"body_mass_kg": 0.70, "com_height_m": 0.060,
                                                   "wheel_radius_m": 0.0320, "motor": {"torque_max_nm": 0.50}}},
]


def _rows_equal(a: np.ndarray, b: np.ndarray) -> bool:
    """Two structured arrays hold the same values, field by field (NaN equal to NaN)."""
    return all(np.array_equal(a[n], b[n], equal_nan=a[n].dtype.kind == "f") for n in a.dtype.names)


def _steps_alike(cfg_all, cfgs_one, n: int = 3, steps: int = 300) -> None:
    """Car i of an N-car step on ``cfg_all`` equals a one-car step on ``cfgs_one[i]``, bit for bit."""
    rng = np.random.default_rng(5)
    st = core.init_state(np.array([0.0, 0.5, 1.0]))
    sts = [core.init_state(np.array([x])) for x in (0.0, 0.5, 1.0)]
    for k in range(steps):
        inp = core.CoreInputs(rng.normal(0, 0.05, n), rng.normal(0, 0.01, n), rng.normal(0, 0.1, n),
                              9.81 + rng.normal(0, 0.1, n), rng.integers(0, 40, (n, 2)) + k, np.ones(n, bool),
                              Neighbours(rng.normal(0, 1, (n, 1)), rng.normal(0, 0.5, (n, 1)),
                                         np.array([[4.0], [2.0], [0.0]]), np.ones((n, 1))),
                              RefInput(np.full(n, 0.01 * k), np.full(n, 0.5), np.ones(n)),
                              np.zeros(n, bool), np.zeros(n, bool), np.full(n, k == 0), np.zeros(n, bool))
        st, out = core.step(cfg_all, st, inp, 0.005)
        for i in range(n):
            one = one_car_inputs(inp, i)
            sts[i], o1 = core.step(cfgs_one[i], sts[i], one, 0.005)
            assert _rows_equal(o1.a[:1], out.a[i:i + 1]), (k, i)
    assert np.any(out.torque_left_nm != 0)


def test_a_mixed_fleets_core_steps_each_car_as_its_own_firmware_would():
    """One core for a mixed fleet: one CONFIG row per car, and car i's step equals the step of a one-car
    core designed on car i's own model (as its SITL firmware is), bit for bit."""
    sc = parse_scenario({**_paper("first_order_undirected"), "robots": MIXED})
    fleet = core.make_fleet_config(sc)
    assert fleet.params.shape == (3,)
    assert len({tuple(r["K"]) for r in fleet.params}) == 3                      # three designs
    assert list(fleet.params["wheel_radius_m"]) == [0.0335, 0.0345, 0.0320]
    assert list(fleet.params["torque_max_nm"]) == [0.40, 0.35, 0.50]
    _steps_alike(fleet, [core.make_config(sc, sc.car_of(r), [r]) for r in sc.robot_ids])
    # the one core with one design for all (what sim did) is not what the firmwares do
    with pytest.raises(AssertionError):
        _steps_alike(core.make_config(sc, sc.car), [core.make_config(sc, sc.car_of(r), [r]) for r in sc.robot_ids],
                     steps=50)


def test_a_uniform_fleet_keeps_one_config_row():
    sc = parse_scenario(_paper("first_order_undirected"))
    fleet = core.make_fleet_config(sc)
    one = core.make_config(sc, sc.car)
    assert fleet.params.shape == (1,) and _rows_equal(fleet.params, one.params)
    assert np.array_equal(fleet.offsets_m, one.offsets_m)
    faster = core.replace(fleet, dt_s=0.01)
    assert faster.params["dt_s"][0] == 0.01 and _rows_equal(faster.params, core.replace(one, dt_s=0.01).params)


def test_a_config_with_the_wrong_number_of_rows_is_refused():
    sc = parse_scenario({**_paper("first_order_undirected"), "robots": MIXED})
    fleet = core.make_fleet_config(sc, ["B", "C"])            # two rows
    inp = core.new_inputs(3)
    z = np.zeros((3, 1))
    with pytest.raises(ConfigError, match="CONFIG rows"):
        core.step_packed(fleet, core.init_state(np.zeros(3)), inp, np.zeros((3, 2), np.int64), z, z, z, z, 0.005)


@pytest.mark.slow
def test_a_mixed_fleet_holds_the_first_order_formation_in_sim(tmp_path):
    """Three different cars, each designed on its own model: every one of the paper's first-order claims
    holds, and the report names no truth (each plant car is the car its firmware knows)."""
    sc = write_scenario(tmp_path, "first_order_undirected", "mixed", robots=MIXED)
    r = cli("sim", sc, "--out", tmp_path / "run", "--no-figures", "--quiet", timeout=300)
    assert r.returncode == 0, r.stderr[-2000:]
    rep = cli("report", tmp_path / "run")
    assert rep.returncode == 0, rep.stdout + rep.stderr
    assert "(truth)" not in rep.stdout


@pytest.mark.slow
def test_a_mixed_fleet_in_lockstep_sitl_equals_sim(tmp_path):
    """The same mixed fleet, 4 s in lockstep SITL (one firmware process per car, each designing on its
    own car) and in sim: the same trajectories, bit for bit."""
    from tests.conftest import NETNS_ERROR, PRIVATE_NETNS

    if not PRIVATE_NETNS:
        pytest.skip(f"needs a private network namespace: {NETNS_ERROR}")
    sc = write_scenario(tmp_path, "first_order_undirected", "mixed", robots=MIXED)
    r = cli("sitl", sc, "--out", tmp_path / "sitl", "--lockstep", "--duration", "4", "--seed", "3", "--bus",
            bus_channel(), "--no-figures", timeout=150)
    assert r.returncode == 0, r.stderr[-3000:]
    r = cli("sim", sc, "--out", tmp_path / "sim", "--duration", "4", "--seed", "3", "--no-figures", "--quiet",
            timeout=150)
    assert r.returncode == 0, r.stderr[-3000:]
    a, s = read_run(tmp_path / "sitl").series, read_run(tmp_path / "sim").series
    assert len(a.t_s) == 800 and np.array_equal(a.t_s, s.t_s), (len(a.t_s), len(s.t_s))
    assert np.array_equal(a.x_m, s.x_m) and np.array_equal(a.pitch_rad, s.pitch_rad), \
        float(np.abs(a.x_m - s.x_m).max())
    assert float(np.abs(a.x_m[-1] - a.x_m[0]).max()) > 0.5     # the cars did move
