"""Odometry calibration closes the formation claim (issues 23 and 27): with every car's true wheel radius
2 % larger than its car file says, the paper's first-order formation misses its 5 cm claim; after
``dualbeacon car calibrate-odometry`` on the same (emulated) cars, the same run holds it."""
from __future__ import annotations

import time

import pytest
import yaml

from base.fleet import load_fleet
from tests.bench_plant import bench
from tests.sitl_helpers import PAPER
from tools.claims import Series, evaluate
from tools.cmd_car import run
from tools.simulate import run_simulation

pytestmark = [pytest.mark.slow, pytest.mark.timeout(300)]
R = 0.0335


def _deployment(tmp):
    paper = yaml.safe_load((PAPER / "first_order_undirected.yaml").read_text())
    cars = []
    for i, r in enumerate(paper["robots"]):
        (tmp / f"car_{r['id']}.yaml").write_text(yaml.safe_dump({"wheel_radius_m": R}))
        cars.append({"id": r["id"], "node_id": i + 1, "offset": r["offset"], "car_file": f"car_{r['id']}.yaml",
                     "can": {"interface": "virtual", "channel": "unused"}})
    fleet = {"kind": "fleet", "name": "paper_fo", **{k: paper[k] for k in ("rates", "observer", "gains", "topology")},
             "cars": cars}
    (tmp / "fleet.yaml").write_text(yaml.safe_dump(fleet, sort_keys=False))
    scen = {"fleet_file": "fleet.yaml", "duration": paper["duration"], "seed": paper["seed"],
            "reference": paper["reference"], "truth": {"wheel_radius_m": R * 1.02},
            "robots": [{"id": r["id"], "x0": r["x0"]} for r in paper["robots"]]}
    (tmp / "scenario.yaml").write_text(yaml.safe_dump(scen, sort_keys=False))
    return tmp / "scenario.yaml"


def _formation_claims(sc, cals=None):
    res = run_simulation(sc, calibrations=cals)
    s = Series(res["t_s"], res["x_m"], res["v_m_s"], res["pitch_rad"], res["fallen"], res["saturated_fraction"])
    return [c for c in evaluate(sc, s) if c.key.startswith("formation_error")]


def test_an_uncalibrated_2_percent_radius_fails_the_claim_and_calibrate_odometry_fixes_it(tmp_path):
    path = _deployment(tmp_path)
    sc = load_fleet(path).scenario
    before = _formation_claims(sc)
    assert any(c.ok is False for c in before), before
    _calibrate_all(path, sc)
    fleet = load_fleet(path)
    cals = {r: fleet.car(r).calibration for r in ("A", "B", "C")}
    for c in cals.values():
        assert abs(c.wheel_radius_left_m / (R * 1.02) - 1) < 0.002
        assert abs(c.wheel_radius_right_m / (R * 1.02) - 1) < 0.002
    after = _formation_claims(fleet.scenario, cals)   # each car's estimator on its own calibration
    assert all(c.ok is not False for c in after) and any(c.ok for c in after), after


def _calibrate_all(path, sc):
    for robot in sc.robot_ids:
        with bench(path, robot, mode="push") as (nodes, link):
            nodes.bench.push_m_s = 0.5
            i = sc.robot_ids.index(robot)

            def ask(q: str, i: int = i, nodes=nodes) -> None:
                if "SECOND" in q:
                    nodes.bench.push(i, 1.5)
                    time.sleep(3.5)
            assert run("calibrate-odometry", str(path), robot, link=link, ask=ask, distance_m=1.5,
                       out=lambda _s: None) == 0


@pytest.mark.usefixtures("private_netns")
def test_the_firmwares_use_their_car_files_calibration_in_sitl(tmp_path):
    """The same, in a lockstep SITL: each firmware reads its own car file through the fleet file."""
    from tests.sitl_helpers import bus_channel, cli

    path = _deployment(tmp_path)
    runs = {}
    for label in ("uncalibrated", "calibrated"):
        if label == "calibrated":
            _calibrate_all(path, load_fleet(path).scenario)
        runs[label] = cli("sitl", path, "--out", tmp_path / label, "--lockstep", "--bus", bus_channel(),
                          "--no-figures", timeout=280)
    bad, good = runs["uncalibrated"], runs["calibrated"]
    assert bad.returncode == 1 and "claims that do not hold: formation_error" in bad.stderr, bad.stderr[-2000:]
    assert good.returncode == 0, good.stderr[-2000:]
    rep = cli("report", tmp_path / "calibrated")
    assert rep.returncode == 0 and "formation" in rep.stdout, rep.stdout
