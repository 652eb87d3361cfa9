"""Fleet files (issue 23): a real deployment's cars and formation, car files with their calibration,
a scenario that names a fleet; every error names the file and the field."""
from __future__ import annotations

import math

import numpy as np
import pytest
import yaml

from base.errors import ConfigError
from base.fleet import Calibration, load_fleet, write_calibration
from firmware_py import core
from tests.bench_plant import write_fleet


def _edit(path, fn):
    doc = yaml.safe_load(path.read_text())
    fn(doc)
    path.write_text(yaml.safe_dump(doc, sort_keys=False))


def test_a_fleet_file_loads_with_its_cars_formation_and_car_files(tmp_path):
    fp = write_fleet(tmp_path, car={"wheel_radius_m": 0.04, "encoder": {"counts_per_rev": 2048}})
    (tmp_path / "keys").mkdir()
    _edit(fp, lambda d: d["cars"][0].update(keys="keys", zenoh={"listen": ["tcp/192.168.1.20:7447"]}))
    f = load_fleet(fp)
    a, b = f.car("A"), f.car("B")
    assert (a.node_id, b.node_id) == (1, 2) and a.can["bitrate"] == 500000
    assert a.car.wheel_radius_m == 0.04 and a.car.counts_per_rev == 2048
    assert a.keys == tmp_path / "keys" and a.zenoh["listen"] == ["tcp/192.168.1.20:7447"]
    assert f.scenario.car_of("A").wheel_radius_m == 0.04 and f.scenario.observer == "first_order"
    assert [r.offset_m for r in f.scenario.robots] == [0.0, 2.0]
    assert a.calibration == Calibration()
    with pytest.raises(ConfigError, match="one of A, B"):
        f.car("Z")


@pytest.mark.parametrize("change, field", [
    (lambda d: d["cars"][1]["can"].update(bitrate=5), "cars[1].can.bitrate"),
    (lambda d: d["cars"][0].pop("node_id"), "cars[0].node_id"),
    (lambda d: d["cars"][0].update(car_file="nope.yaml"), "cars[0].car_file"),
    (lambda d: d["cars"][0].update(keys="nokeys"), "cars[0].keys"),
    (lambda d: d["cars"][0].update(zenoh={"connect": ["localhost"]}), "cars[0].zenoh.connect"),
    (lambda d: d["cars"][0].update(colour="red"), "cars[0].colour"),
    (lambda d: d.update(kind="scenario"), "kind"),
    (lambda d: d.update(gains={"k": "x"}), "gains.k"),
])
def test_fleet_errors_name_the_file_and_the_field(tmp_path, change, field):
    fp = write_fleet(tmp_path)
    _edit(fp, change)
    with pytest.raises(ConfigError) as e:
        load_fleet(fp)
    assert str(fp) in str(e.value) and field in str(e.value)


def test_a_car_files_calibration_is_checked_and_written(tmp_path):
    fp = write_fleet(tmp_path)
    cf = tmp_path / "car_A.yaml"
    write_calibration(cf, "imu", {"gyro_bias_rad_s": 0.01, "pitch_offset_rad": -0.02, "date": "2026-12-18"})
    write_calibration(cf, "odometry", {"counts_per_m_left": 7000.0, "counts_per_m_right": 7100.0})
    cal = load_fleet(fp).car("A").calibration
    assert cal.gyro_bias_rad_s == 0.01 and cal.pitch_offset_rad == -0.02 and cal.imu_done
    assert math.isclose(cal.wheel_radius_left_m, 1560 / (2 * math.pi * 7000.0))
    assert yaml.safe_load(cf.read_text())["wheel_radius_m"] == 0.0335      # the rest is kept
    write_calibration(cf, "odometry", {"counts_per_m_left": -1.0})
    with pytest.raises(ConfigError, match=r"car_A.yaml.*calibration.odometry.counts_per_m_left"):
        load_fleet(fp)


def test_a_scenario_names_a_fleet_and_adds_the_simulation(tmp_path):
    fp = write_fleet(tmp_path)
    sp = tmp_path / "sim.yaml"
    sp.write_text(yaml.safe_dump({"fleet_file": "fleet.yaml", "duration": 3.0,
                                  "robots": [{"id": "B", "x0": 1.5, "truth": {"body_mass_kg": 1.0}}],
                                  "reference": {"velocity": [[0.0, 0.2]]}}))
    f = load_fleet(sp)
    sc = f.scenario
    assert f.source == str(fp) and sc.source == str(sp) and sc.duration_s == 3.0 and sc.reference.velocity == ((0.0, 0.2),)
    assert [r.x0_m for r in sc.robots] == [0.0, 1.5] and sc.robots[1].truth == {"body_mass_kg": 1.0}
    sp.write_text(yaml.safe_dump({"fleet_file": "fleet.yaml", "observer": "second_order"}))
    with pytest.raises(ConfigError, match=r"sim.yaml.*observer"):
        load_fleet(sp)


def _run(cfg, gp, ax, az, speed, n=200):
    s = core.init_state(np.zeros(1))
    inp = core.new_inputs(1)
    inp["gyro_pitch_rad_s"], inp["accel_x_m_s2"], inp["accel_z_m_s2"], inp["sensors_valid"] = gp, ax, az, True
    from firmware_py.estimator import estimate_car

    p = cfg.params[0]
    st = s.a
    for k in range(n):
        estimate_car(p, st[0], inp[0], np.array([speed * k, speed * k], dtype=np.int64))
    return st[0].copy()


def test_the_estimator_takes_the_calibration_and_is_unchanged_without(tmp_path):
    sc = load_fleet(write_fleet(tmp_path)).scenario
    car = sc.car_of("A")
    plain = core.make_config(sc, car, ["A"])
    zero = core.make_config(sc, car, ["A"], Calibration())
    assert plain.params.tobytes() == zero.params.tobytes()
    b, off, g = 0.02, 0.03, 9.81
    cal = core.make_config(sc, car, ["A"], Calibration(gyro_bias_rad_s=b, pitch_offset_rad=off,
                                                        wheel_radius_left_m=0.034, wheel_radius_right_m=0.034))
    # a biased, pitched IMU with the calibration reads as a clean one without
    clean = _run(plain, 0.0, 0.0, g, 0)
    fixed = _run(cal, b, -g * math.sin(off), g * math.cos(off), 0)
    assert abs(fixed["pitch_rad"] - clean["pitch_rad"]) < 1e-9
    assert abs(fixed["gyro_bias_rad_s"] - clean["gyro_bias_rad_s"]) < 1e-9
    # the wheels' radius scales the odometry
    rolled = _run(cal, b, -g * math.sin(off), g * math.cos(off), 10)["x_m"] / _run(plain, 0.0, 0.0, g, 10)["x_m"]
    assert rolled == pytest.approx(0.034 / 0.0335, rel=2e-3)
