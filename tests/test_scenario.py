"""Scenario schema: the paper files load; bad files fail with one clear line naming file, field and expectation."""
from __future__ import annotations

import copy
import math
import pathlib
import subprocess
import sys
import tempfile

import numpy as np
import pytest
import yaml
from hypothesis import HealthCheck, given, settings, strategies as st

from base.errors import ConfigError
from base.config import MAX_ROBOTS, load_scenario, parse_scenario

ROOT = pathlib.Path(__file__).resolve().parent.parent
PAPER = sorted((ROOT / "scenarios" / "paper").glob("*.yaml"))
BASE = yaml.safe_load((ROOT / "scenarios" / "paper" / "first_order_undirected.yaml").read_text())
DUALBEACON = pathlib.Path(sys.executable).with_name("dualbeacon")
TMP = pathlib.Path(tempfile.mkdtemp(prefix="dualbeacon_scenario_test_"))


@pytest.mark.parametrize("path", PAPER, ids=[p.stem for p in PAPER])
def test_paper_scenarios_load(path):
    sc = load_scenario(path)
    assert sc.name == path.stem
    assert sc.source == str(path)
    # the cars start at rest at 0, 0.5 and 1.0 m, not in formation
    assert [r.x0_m for r in sc.robots] == [0.0, 0.5, 1.0][:len(sc.robots)]
    assert sc.rates.plant_hz % sc.rates.control_hz == 0 and sc.rates.control_hz % sc.rates.beacon_hz == 0
    if len(sc.robots) == 3:
        assert {r.id: r.offset_m for r in sc.robots} == {"A": 0.0, "B": 4.0, "C": 2.0}


def test_the_paper_sets_cover_all_six():
    assert {p.stem for p in PAPER} == {"position_sync", "speed_sync", "first_order_undirected",
                                       "first_order_directed", "second_order_undirected", "second_order_directed"}


# ------------------------------------------------------------------ mutations of a valid scenario
def _set(doc, dotted, value):
    d = doc
    keys = dotted.split(".")
    for k in keys[:-1]:
        d = d[int(k)] if isinstance(d, list) else d.setdefault(k, {})
    if isinstance(d, list):
        d[int(keys[-1])] = value
    else:
        d[keys[-1]] = value


bad_number = st.sampled_from([-1.0, -1e9, math.nan, math.inf, -math.inf, "fast", [1, 2], True, {"v": 1}])
numeric_fields = st.sampled_from([
    ("duration", "duration"), ("rates.control_hz", "rates.control_hz"), ("rates.plant_hz", "rates.plant_hz"),
    ("rates.beacon_hz", "rates.beacon_hz"), ("gains.k", "gains.k"), ("gains.k_bx", "gains.k_bx"),
    ("controller.r", "controller.r"), ("limits.v_max_m_s", "limits.v_max_m_s"),
    ("limits.a_max_m_s2", "limits.a_max_m_s2"),
])
nan_only_fields = st.sampled_from([("robots.1.offset", "robots[1].offset"), ("robots.0.x0", "robots[0].x0"),
                                   ("reference.x0", "reference.x0")])
wrong_type = st.sampled_from([
    ("seed", "x", "seed"), ("seed", 1.5, "seed"), ("seed", -3, "seed"), ("observer", 5, "observer"),
    ("observer", "third_order", "observer"), ("topology.directed", "yes", "topology.directed"),
    ("name", 12, "name"), ("name", "", "name"), ("rates", [200], "rates"), ("gains", "strong", "gains"),
    ("controller.q", "x", "controller.q"), ("controller.q", [1, 2, 3], "controller.q"),
    ("controller.method", "pid", "controller.method"), ("reference.velocity", "fast", "reference.velocity"),
    ("reference.velocity", [[0.0, 0.5], [-1.0, 0.2]], "reference.velocity[1][0]"),
    ("reference.velocity", [[0.0, 9.0]], "reference.velocity[0][1]"),
    ("robots.0.id", 7, "robots[0].id"), ("robots.0.id", "has space", "robots[0].id"),
    ("topology.edges", "A-B", "topology.edges"), ("topology.edges", [["A"]], "topology.edges[0]"),
    ("gains.csi_poles", [-5.0, 1.0], "gains.csi_poles"), ("limits.sensor_timeout_periods", 0,
                                                         "limits.sensor_timeout_periods"),
    ("noise", "on", "noise"), ("car", [1], "car"),
])
ident = st.from_regex(r"[a-z]{3,10}", fullmatch=True)
unknown_key_places = st.sampled_from([("", None), ("rates", "rates"), ("gains", "gains"), ("topology", "topology"),
                                      ("robots.0", "robots[0]"), ("limits", "limits"), ("reference", "reference")])


@st.composite
def mutation(draw):
    """(mutated doc, field named in the error)."""
    doc = copy.deepcopy(BASE)
    kind = draw(st.sampled_from(["number", "nan", "type", "unknown_key", "unknown_id", "duplicate", "self_loop",
                                 "rates", "empty", "too_many", "node_id", "car"]))
    if kind == "number":
        (dotted, field), v = draw(numeric_fields), draw(bad_number)
        _set(doc, dotted, copy.deepcopy(v))
        return doc, field
    if kind == "nan":
        (dotted, field) = draw(nan_only_fields)
        _set(doc, dotted, draw(st.sampled_from([math.nan, math.inf, "0.5m"])))
        return doc, field
    if kind == "type":
        dotted, v, field = draw(wrong_type)
        _set(doc, dotted, copy.deepcopy(v))
        return doc, field
    if kind == "unknown_key":
        where, prefix = draw(unknown_key_places)
        key = draw(ident.filter(lambda k: k not in ("name", "seed", "noise", "car", "fleet", "can", "zenoh", "id",
                                                    "offset", "velocity", "directed", "edges", "gains", "rates",
                                                    "robots", "limits", "reference", "topology", "observer",
                                                    "controller", "duration", "description", "gamma", "method",
                                                    "poles", "feedforward")))
        target = doc
        for k in where.split(".") if where else []:
            target = target[int(k)] if isinstance(target, list) else target.setdefault(k, {})
        target[key] = 1
        return doc, f"{prefix}.{key}" if prefix else key
    if kind == "unknown_id":
        which = draw(st.sampled_from(["edge0", "edge1", "ref"]))
        bad = draw(st.sampled_from(["Z", "D", "a", "A1"]))
        if which == "ref":
            i = draw(st.integers(0, 2))
            doc["topology"]["reference_to"][i] = bad
            return doc, f"topology.reference_to[{i}]"
        i = draw(st.integers(0, 2))
        j = 0 if which == "edge0" else 1
        doc["topology"]["edges"][i][j] = bad
        return doc, f"topology.edges[{i}][{j}]"
    if kind == "duplicate":
        i = draw(st.integers(1, 2))
        doc["robots"][i]["id"] = doc["robots"][draw(st.integers(0, i - 1))]["id"]
        return doc, f"robots[{i}].id"
    if kind == "self_loop":
        i = draw(st.integers(0, 2))
        r = draw(st.sampled_from(["A", "B", "C"]))
        doc["topology"]["edges"][i] = [r, r]
        return doc, f"topology.edges[{i}]"
    if kind == "rates":
        ctl = draw(st.sampled_from([300, 333, 150, 70]))
        doc["rates"] = {"control_hz": ctl, "plant_hz": 1000, "beacon_hz": 10}
        return doc, "rates.plant_hz"
    if kind == "empty":
        doc["robots"] = draw(st.sampled_from([[], None, "A,B,C", {}]))
        return doc, "robots"
    if kind == "car":
        override, field = draw(st.sampled_from([
            ({"body_mass_kg": math.nan}, "car.body_mass_kg"), ({"com_height_m": -0.1}, "car.com_height_m"),
            ({"motor": {"current_lag_s": 0.0}}, "car.current_lag_s"), ({"motor": {"bogus": 1}}, "car.motor.bogus"),
            ({"imu": {"gyro_noise_rad_s": 0.1}}, "car.imu.gyro_noise_rad_s"), ({"wheels": 2}, "car.wheels"),
            ({"encoder": 5}, "car.encoder"), ({"fall_pitch_rad": math.inf}, "car.fall_pitch_rad")]))
        doc["car"] = copy.deepcopy(override)
        return doc, field
    if kind == "node_id":
        doc["robots"][1]["node_id"] = draw(st.sampled_from([0, 64, -1, "x"]))
        return doc, "robots[1].node_id"
    n = draw(st.integers(MAX_ROBOTS + 1, MAX_ROBOTS + 5))
    doc["robots"] = [{"id": f"R{i}", "offset": 0.0, "x0": float(i)} for i in range(n)]
    doc["topology"] = {"directed": False, "edges": [], "reference_to": ["R0"]}
    return doc, "robots"


def _write(doc, name="bad.yaml"):
    p = TMP / name
    p.write_text(yaml.safe_dump(doc, sort_keys=False))
    return p


@settings(database=None, max_examples=250, deadline=None, suppress_health_check=[HealthCheck.too_slow])
@given(mutation())
def test_bad_scenario_names_file_field_and_expectation(mut):
    doc, field = mut
    p = _write(doc)
    with pytest.raises(ConfigError) as ei:
        load_scenario(p)
    e = ei.value
    msg = str(e)
    assert e.path == str(p) and msg.startswith(str(p))
    assert e.field == field, msg
    assert f"'{field}'" in msg
    assert "expected " in msg and e.expected and e.expected in msg
    assert "\n" not in msg


def test_mutation_base_is_valid_and_a_1000_car_fleet_is_accepted():
    parse_scenario(copy.deepcopy(BASE), "base.yaml")
    doc = copy.deepcopy(BASE)
    doc["robots"] = [{"id": f"R{i}", "offset": float(i), "x0": float(i)} for i in range(MAX_ROBOTS)]
    doc["topology"] = {"directed": False, "edges": [[f"R{i}", f"R{i + 1}"] for i in range(MAX_ROBOTS - 1)],
                       "reference_to": ["R0"]}
    sc = parse_scenario(doc, "big.yaml")
    assert len(sc.robots) == MAX_ROBOTS


def test_malformed_yaml_reports_line_number():
    p = TMP / "syntax.yaml"
    p.write_text("name: x\nduration: 5\nrobots:\n  - {id: A, offset: 0\n  - {id: B}\n")
    with pytest.raises(ConfigError) as ei:
        load_scenario(p)
    msg = str(ei.value)
    assert str(p) in msg and "line " in msg and "valid YAML" in msg
    line = int(msg.split("line ")[1].split(",")[0])
    assert 4 <= line <= 6


def test_missing_file():
    with pytest.raises(ConfigError) as ei:
        load_scenario(TMP / "nope.yaml")
    assert "nope.yaml" in str(ei.value)


# ------------------------------------------------------------------ the command line
def _cli(*args):
    return subprocess.run([str(DUALBEACON), *map(str, args)], capture_output=True, text=True, timeout=120)


@pytest.mark.parametrize("case", ["field", "syntax"])
def test_cli_bad_scenario_one_line_exit_2(tmp_path, case):
    doc = copy.deepcopy(BASE)
    if case == "field":
        doc["robots"][1]["offset"] = "four"
        field = "robots[1].offset"
        p = tmp_path / "BAD.yaml"
        p.write_text(yaml.safe_dump(doc))
    elif case == "unknown_id":
        doc["topology"]["edges"][2] = ["A", "Q"]
        field = "topology.edges[2][1]"
        p = tmp_path / "BAD.yaml"
        p.write_text(yaml.safe_dump(doc))
    else:
        field = "line 3"
        p = tmp_path / "BAD.yaml"
        p.write_text("name: x\nrobots: [\n  {id: A: B}\n")
    out = tmp_path / "out"
    r = _cli("sim", p, "--out", out)
    assert r.returncode == 2, r.stderr
    lines = r.stderr.strip().splitlines()
    assert len(lines) == 1, r.stderr
    assert str(p) in lines[0] and field in lines[0]
    assert "Traceback" not in r.stderr and "Traceback" not in r.stdout
    assert not (out / "run.mcap").exists()


# ------------------------------------------------------------------ the car block (base/car.py)
@pytest.mark.parametrize("override,field", [({"body_mass_kg": -0.5}, "car.body_mass_kg"),
                                            ({"motor": {"torque_max_nm": "lots"}}, "car.torque_max_nm"),
                                            ({"motor": {"bogus": 1}}, "car.motor.bogus"),
                                            ({"imu": 3}, "car.imu"),
                                            ({"wheel_size": 1}, "car.wheel_size"),
                                            ({"motor": {"gain_mismatch": 0.1}}, "car.motor.gain_mismatch"),
                                            ({"encoder": {"counts_per_rev": 100.5}}, "car.counts_per_rev")])
def test_car_overrides_validated(override, field):
    """The car block holds what a controller may know; the simulator's own parameters are refused there."""
    from base.car import load_car_model
    with pytest.raises(ConfigError) as ei:
        load_car_model(override, "s.yaml")
    assert ei.value.field == field and "s.yaml" in str(ei.value)


@pytest.mark.parametrize("override,field", [({"imu": {"gyro_noise_rad_s": -1.0}}, "truth.gyro_noise_rad_s"),
                                            ({"fall_pitch_rad": 0.0}, "truth.fall_pitch_rad"),
                                            ({"imu": {"bogus": 1}}, "truth.imu.bogus"),
                                            ({"wheel_radius_m": 0.0}, "truth.wheel_radius_m")])
def test_truth_overrides_validated(override, field):
    from sim_plant.params import load_car_params
    with pytest.raises(ConfigError) as ei:
        load_car_params(override, "s.yaml")
    assert ei.value.field == field and "s.yaml" in str(ei.value)


def test_truth_extends_the_nominal_car_and_defaults_to_it():
    """The plant's car is the controller's car plus the simulator's parameters, unless truth says otherwise."""
    from dataclasses import asdict
    from sim_plant.params import truths_for
    sc = parse_scenario({**copy.deepcopy(BASE), "car": {"body_mass_kg": 1.2}})
    truth = truths_for(sc)[0]
    assert sc.car.body_mass_kg == truth.body_mass_kg == 1.2
    assert {k: v for k, v in asdict(truth).items() if k in asdict(sc.car)} == asdict(sc.car)
    assert truth.gyro_noise_rad_s > 0 and not hasattr(sc.car, "gyro_noise_rad_s")
    sc2 = parse_scenario({**copy.deepcopy(BASE), "truth": {"wheel_radius_m": 0.034, "imu": {"gyro_noise_rad_s": 0}}})
    t2 = truths_for(sc2)[2]
    assert (t2.wheel_radius_m, t2.gyro_noise_rad_s, sc2.car.wheel_radius_m) == (0.034, 0.0, 0.0335)


def test_each_robot_has_its_own_car_and_truth():
    """robots[].car (what that car's firmware knows) and robots[].truth (what the plant simulates of it)
    go on top of the scenario's blocks; a car without its own takes the scenario's."""
    from sim_plant.params import truths_for
    doc = copy.deepcopy(BASE)
    doc["car"] = {"body_mass_kg": 1.0}
    doc["truth"] = {"com_height_m": 0.08}
    doc["robots"][1]["car"] = {"wheel_radius_m": 0.04, "motor": {"torque_max_nm": 0.5}}
    doc["robots"][2]["truth"] = {"wheel_radius_m": 0.0338}
    sc = parse_scenario(doc)
    a, b, c = (sc.car_of(i) for i in ("A", "B", "C"))
    assert a == c == sc.car and a.body_mass_kg == 1.0
    assert (b.body_mass_kg, b.wheel_radius_m, b.torque_max_nm) == (1.0, 0.04, 0.5)
    ta, tb, tc = truths_for(sc)
    assert (ta.com_height_m, tb.com_height_m, tc.com_height_m) == (0.08, 0.08, 0.08)
    assert (ta.wheel_radius_m, tb.wheel_radius_m, tc.wheel_radius_m) == (0.0335, 0.04, 0.0338)
    doc["robots"][1]["car"] = {"wheel_radius_m": -1}
    with pytest.raises(ConfigError) as ei:
        parse_scenario(doc, "mixed.yaml")
    assert ei.value.field == "robots[1].car.wheel_radius_m" and "mixed.yaml" in str(ei.value)
    doc["robots"][1]["car"] = {}
    doc["robots"][2]["truth"] = {"imu": {"gyro_noise_rad_s": "x"}}
    with pytest.raises(ConfigError) as ei:
        truths_for(parse_scenario(doc, "mixed.yaml"))
    assert ei.value.field == "robots[2].truth.gyro_noise_rad_s"


def test_truth_spread_is_seeded_per_car_and_bounded():
    from sim_plant.params import truths_for
    doc = {**copy.deepcopy(BASE), "truth_spread": {"body_mass_kg": 0.1, "wheel_radius_m": 0.01}}
    t1, t2 = truths_for(parse_scenario(doc)), truths_for(parse_scenario(doc))
    assert t1 == t2
    m = np.array([t.body_mass_kg for t in t1]) / 0.9
    r = np.array([t.wheel_radius_m for t in t1]) / 0.0335
    assert np.all(np.abs(m - 1) <= 0.1) and np.all(np.abs(r - 1) <= 0.01) and len(set(m)) == 3
    assert np.all(m != 1) and all(t.com_height_m == 0.07 for t in t1)
    t3 = truths_for(parse_scenario({**doc, "seed": 2}))
    assert [t.body_mass_kg for t in t3] != [t.body_mass_kg for t in t1]
    for bad, field in (({"wheels": 0.1}, "truth_spread.wheels"), ({"body_mass_kg": 0.9}, "truth_spread.body_mass_kg")):
        with pytest.raises(ConfigError) as ei:
            truths_for(parse_scenario({**doc, "truth_spread": bad}))
        assert ei.value.field == field


# (found as a bug at 8f8a67a: NaN/inf passed the `v < 0` and `<= 0` checks; fixed in eafc5f6)
@pytest.mark.parametrize("override,field", [({"body_mass_kg": math.nan}, "truth.body_mass_kg"),
                                            ({"com_height_m": math.inf}, "truth.com_height_m"),
                                            ({"imu": {"gyro_noise_rad_s": math.nan}}, "truth.gyro_noise_rad_s"),
                                            ({"motor": {"current_lag_s": 0.0}}, "truth.current_lag_s")])
def test_car_overrides_reject_non_finite_and_zero_lag(override, field):
    from sim_plant.params import load_car_params
    with pytest.raises(ConfigError) as ei:
        load_car_params(override, "s.yaml")
    assert ei.value.field == field


# (found as a bug at 8f8a67a: the car block was checked only when a run started; fixed in eafc5f6)
def test_bad_car_block_rejected_on_load(tmp_path):
    doc = copy.deepcopy(BASE)
    doc["car"] = {"bogus": 1}
    p = _write(doc, "badcar.yaml")
    with pytest.raises(ConfigError) as ei:
        load_scenario(p)
    assert ei.value.field == "car.bogus" and str(p) in str(ei.value)
    # and `sim` stops before writing anything
    out = tmp_path / "out"
    r = _cli("sim", p, "--out", out)
    assert r.returncode == 2 and len(r.stderr.strip().splitlines()) == 1 and "car.bogus" in r.stderr
    assert not (out / "run.mcap").exists()


# ------------------------------------------------------------------ durations and seeds the run cannot use
def test_duration_shorter_than_a_control_period_is_a_config_error():
    doc = copy.deepcopy(BASE)
    doc["duration"] = 0.001
    with pytest.raises(ConfigError) as ei:
        load_scenario(_write(doc, "short.yaml"))
    assert ei.value.field == "duration"


@pytest.mark.parametrize("flag,value", [("--duration", "-1"), ("--duration", "nan"), ("--seed", "-4")])
def test_cli_bad_overrides_one_line_exit_2(tmp_path, flag, value):
    args = ["--duration", "1"] if flag == "--seed" else []
    r = _cli("sim", ROOT / "scenarios" / "paper" / "first_order_undirected.yaml", "--out", tmp_path / "o",
             "--quiet", "--no-figures", flag, value, *args)
    assert "Traceback" not in r.stderr
    lines = r.stderr.strip().splitlines()
    assert r.returncode == 2 and len(lines) == 1 and flag.lstrip("-") in lines[0], r.stderr[-300:]


def test_negative_reference_start_time_is_a_config_error():
    doc = copy.deepcopy(BASE)
    doc["reference"]["velocity"] = [[-1.0, 0.5], [20.0, -0.5]]
    with pytest.raises(ConfigError) as ei:
        load_scenario(_write(doc, "negref.yaml"))
    assert ei.value.field == "reference.velocity[0][0]"


@pytest.mark.parametrize("command", ["sim", "sitl"])
def test_bad_truth_block_rejected_before_a_run(tmp_path, command):
    """A wrong truth: block (what only the plant knows) names its file and field before anything runs."""
    doc = copy.deepcopy(BASE)
    doc["truth"] = {"imu": {"gyro_noise_rad_s": "lots"}}
    p = _write(doc, "badtruth.yaml")
    r = subprocess.run([sys.executable, "-m", "tools.cli", command, str(p), "--out", str(tmp_path / "o")],
                       capture_output=True, text=True, timeout=120)
    assert r.returncode == 2, r.stderr
    assert "truth.gyro_noise_rad_s" in r.stderr and str(p) in r.stderr
    assert not (tmp_path / "o" / "run.mcap").exists()
