"""``dualbeacon car`` against the plant on the bench (issue 23): check passes on a healthy emulated car
and names each injected fault; calibrate-imu recovers an injected gyro bias and mounting pitch and
refuses a moving car; test-motors finds a reversed motor, a reversed encoder and a driver without its
watchdog; calibrate-odometry recovers a per-wheel radius error. Real parts: the plant's nodes, the DBC
and E2E codecs on a python-can ``virtual`` bus, the car files on disk."""
from __future__ import annotations

import math
import time

import pytest

from base.fleet import load_fleet
from tests.bench_plant import bench, write_fleet
from tools.car.link import Refused
from tools.cmd_car import run

pytestmark = pytest.mark.timeout(120)


def _check(fp, faults=(), robot="A"):
    lines: list[str] = []
    with bench(fp, robot, faults) as (_nodes, link):
        rc = run("check", str(fp), robot, link=link, out=lines.append)
    named: dict[str, str] = {}
    for ln in lines:
        if ln[:4] in ("PASS", "WARN", "FAIL"):
            name = ln[6:23].strip()
            named[name if name not in named else f"{name} #{len(named)}"] = ln
    return rc, named


def test_check_passes_on_a_healthy_car(tmp_path):
    rc, lines = _check(write_fleet(tmp_path))
    assert rc == 0, "\n".join(lines.values())
    for name in ("node motor_driver", "node imu", "node encoders", "sensor stream", "E2E", "controller",
                 "IMU gravity", "gyro at rest", "IMU tilt", "encoders"):
        assert lines[name].startswith("PASS"), lines[name]


@pytest.mark.parametrize("fault, name, words", [
    ("A:missing_node=imu", "node imu", "missing"),
    ("A:missing_node=motor_driver", "node motor_driver", "missing"),
    ("A:bus_off", "controller", "BUS-OFF"),
    ("A:gyro_bias=0.05", "gyro at rest", "calibrate-imu"),
    ("A:mount_pitch=0.05", "IMU tilt", "mounted pitched"),
])
def test_check_names_each_injected_fault(tmp_path, fault, name, words):
    rc, lines = _check(write_fleet(tmp_path), (fault,))
    assert rc == 1
    assert lines[name].startswith("FAIL") and words in lines[name], lines[name]
    failed = [k for k, v in lines.items() if v.startswith("FAIL")]
    assert name in failed


def test_calibrate_imu_recovers_bias_and_mounting_pitch_and_the_estimator_gets_them(tmp_path):
    fp = write_fleet(tmp_path)
    with bench(fp, "A", ("A:gyro_bias=0.03", "A:mount_pitch=0.04")) as (nodes, link):
        rc = run("calibrate-imu", str(fp), "A", link=link, ask=lambda _q: None, seconds=3.0, out=print)
        truth_bias = nodes.bench.gyro_bias[0, 0] + 0.03
    assert rc == 0
    cal = load_fleet(fp).car("A").calibration
    assert abs(cal.gyro_bias_rad_s - truth_bias) <= 0.1 * abs(truth_bias)
    assert abs(cal.pitch_offset_rad - 0.04) <= 0.005
    assert cal.imu_date and cal.imu_date[:2] == "20"
    # the core's CONFIG record carries them
    from firmware_py import core

    sc = load_fleet(fp).scenario
    p = core.make_config(sc, sc.car_of("A"), ["A"], cal).params[0]
    assert p["cal_gyro_bias_rad_s"] == cal.gyro_bias_rad_s and p["cal_pitch_offset_rad"] == cal.pitch_offset_rad
    # and then check passes the gyro and the tilt
    rc, lines = _check(fp, ("A:gyro_bias=0.03", "A:mount_pitch=0.04"))
    assert lines["gyro at rest"].startswith("PASS") and lines["IMU tilt"].startswith("PASS"), lines


def test_calibrate_imu_refuses_a_moving_car(tmp_path):
    fp = write_fleet(tmp_path)
    with bench(fp) as (nodes, link):
        nodes.bench.wobble_rad[0] = 0.05
        with pytest.raises(Refused, match="the car moves"):
            run("calibrate-imu", str(fp), "A", link=link, ask=lambda _q: None, seconds=1.5)
    assert load_fleet(fp).car("A").calibration.imu_date is None


def _motors(fp, faults):
    lines: list[str] = []
    with bench(fp, "A", faults) as (nodes, link):
        def ask(q: str) -> None:          # the user's hand: one full turn forward of the wheel asked for
            if "by hand" in q:
                nodes.bench.hand_turn(0, 0 if "LEFT" in q else 1, 2 * math.pi, 0.5)
                time.sleep(0.7)
        rc = run("test-motors", str(fp), "A", link=link, ask=ask, out=lines.append)
    return rc, lines


def test_test_motors_passes_a_healthy_car(tmp_path):
    rc, lines = _motors(write_fleet(tmp_path), ())
    assert rc == 0, "\n".join(lines)
    assert sum(ln.startswith("PASS") for ln in lines) == 5


@pytest.mark.parametrize("fault, line, words", [
    ("A:reversed_motor=left", "motor left", "BACKWARDS"),
    ("A:reversed_encoder=right", "encoder right", "A and B"),
    ("A:stuck_encoder=left", "encoder left", "stuck"),
    ("A:ignore_watchdog", "watchdog", "NOT SAFE"),
])
def test_test_motors_says_what_is_wrong(tmp_path, fault, line, words):
    rc, lines = _motors(write_fleet(tmp_path), (fault,))
    assert rc == 1
    bad = [ln for ln in lines if ln.startswith("FAIL")]
    assert any(line in ln and words in ln for ln in bad), "\n".join(lines)


def test_calibrate_odometry_recovers_a_per_wheel_radius_error(tmp_path):
    fp = write_fleet(tmp_path)
    out: list[str] = []
    with bench(fp, "A", ("A:radius_left=1.02", "A:radius_right=1.01"), "push") as (nodes, link):
        nodes.bench.push_m_s = 0.5

        def ask(q: str) -> None:
            if "SECOND" in q:
                nodes.bench.push(0, 1.5)
                time.sleep(3.5)
        assert run("calibrate-odometry", str(fp), "A", link=link, ask=ask, distance_m=1.5, out=out.append) == 0
    cal = load_fleet(fp).car("A").calibration
    r = 0.0335
    assert abs(cal.wheel_radius_left_m / (r * 1.02) - 1) < 0.002, out
    assert abs(cal.wheel_radius_right_m / (r * 1.01) - 1) < 0.002, out
    assert any("mismatched wheels" in ln for ln in out)


def test_calibrate_odometry_refuses_mismatched_wheels(tmp_path):
    fp = write_fleet(tmp_path)
    with bench(fp, "A", ("A:radius_left=1.05",), "push") as (nodes, link):
        nodes.bench.push_m_s = 0.5

        def ask(q: str) -> None:
            if "SECOND" in q:
                nodes.bench.push(0, 1.0)
                time.sleep(2.5)
        with pytest.raises(Refused, match="mismatched wheels"):
            run("calibrate-odometry", str(fp), "A", link=link, ask=ask, distance_m=1.0)


def test_check_sees_zenoh_peers_and_certificates(tmp_path):
    import socket

    from tests.sitl_helpers import cli

    fp = write_fleet(tmp_path)
    assert cli("keys", "init", tmp_path / "keys", "--cars", "A,B", "--fleet", "bench").returncode == 0
    up = socket.socket()
    up.bind(("127.0.0.1", 0))
    up.listen()
    down = socket.socket()
    down.bind(("127.0.0.1", 0))         # bound, never listening: refused
    import yaml

    doc = yaml.safe_load(fp.read_text())
    doc["cars"][0].update(keys="keys", zenoh={"connect": [f"tcp/127.0.0.1:{up.getsockname()[1]}"]})
    doc["cars"][1].update(zenoh={"listen": [f"tcp/127.0.0.1:{down.getsockname()[1]}"]})
    fp.write_text(yaml.safe_dump(doc))
    try:
        rc, lines = _check(fp)
    finally:
        up.close()
        down.close()
    assert lines["certificates"].startswith("PASS"), lines["certificates"]
    peers = [ln for k, ln in lines.items() if k.startswith("zenoh peer")]
    assert rc == 1 and len(peers) == 2, peers
    assert any(ln.startswith("PASS") and "reachable" in ln for ln in peers), peers
    assert any(ln.startswith("FAIL") and "unreachable" in ln for ln in peers), peers
