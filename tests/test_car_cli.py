"""``dualbeacon car`` and ``dualbeacon plant --bench --fault`` as processes, over the test session's
udp_multicast bus (a private network namespace): the plant emulates a car on its stand with a fault
given on its command line or in the scenario's ``plant_faults:``; ``car check`` names it and exits 1."""
from __future__ import annotations

import subprocess

import pytest
import yaml

from tests.bench_plant import write_fleet
from tests.sitl_helpers import DUALBEACON, bus_channel, cli

pytestmark = [pytest.mark.timeout(180)]


def _plant(scenario, bus, *extra):
    return subprocess.Popen([str(DUALBEACON), "plant", "--scenario", str(scenario), "--bench", "stand", "--no-wait",
                             "--no-zenoh", "--insecure", "--bus", bus, "--duration", "60", *extra],
                            stdout=subprocess.DEVNULL, stderr=subprocess.PIPE, text=True, start_new_session=True)


@pytest.mark.usefixtures("private_netns")
@pytest.mark.parametrize("how", ["option", "scenario"])
def test_car_check_names_a_missing_node_of_the_plant_process(tmp_path, how):
    fleet = write_fleet(tmp_path)
    scen = tmp_path / "bench.yaml"
    doc = {"fleet_file": fleet.name, "duration": 60}
    if how == "scenario":
        doc["plant_faults"] = {"A": {"missing_node": "encoders"}}
    scen.write_text(yaml.safe_dump(doc))
    bus = bus_channel()
    plant = _plant(scen, bus, *(["--fault", "A:missing_node=encoders"] if how == "option" else []))
    try:
        started = plant.stderr.readline()     # "plant: 2 car(s), bus ...": its nodes send from now on
        assert started.startswith("plant:"), started + plant.stderr.read()
        r = cli("car", "check", scen, "--robot", "A", "--bus", bus, "--seconds", "1.5", timeout=120)
    finally:
        plant.terminate()
        err = plant.communicate(timeout=20)[1]
    assert r.returncode == 1, r.stdout + r.stderr + err
    line = next(ln for ln in r.stdout.splitlines() if "node encoders" in ln)
    assert line.startswith("FAIL") and "missing" in line, r.stdout
    assert next(ln for ln in r.stdout.splitlines() if "node imu" in ln).startswith("PASS"), r.stdout


def test_bad_fault_and_bad_fleet_name_the_field(tmp_path):
    fleet = write_fleet(tmp_path)
    r = cli("plant", "--scenario", fleet, "--fault", "A:reversed_motor=up", "--no-zenoh", "--insecure",
            "--bus", "virtual:x", "--bench", "stand", "--no-wait", "--duration", "0.1")
    assert r.returncode == 2 and "A:reversed_motor=up" in r.stderr and "left, right" in r.stderr, r.stderr
    doc = yaml.safe_load(fleet.read_text())
    doc["cars"][1]["can"]["bitrate"] = 5
    fleet.write_text(yaml.safe_dump(doc))
    r = cli("car", "check", fleet, "--robot", "A")
    assert r.returncode == 2 and str(fleet) in r.stderr and "cars[1].can.bitrate" in r.stderr, r.stderr
    assert "Traceback" not in r.stderr


@pytest.mark.usefixtures("private_netns")
def test_test_motors_finds_a_reversed_motor_of_the_plant_process(tmp_path):
    fleet = write_fleet(tmp_path)
    bus = bus_channel()
    plant = _plant(fleet, bus, "--fault", "A:reversed_motor=right")
    try:
        started = plant.stderr.readline()
        assert started.startswith("plant:"), started + plant.stderr.read()
        r = cli("car", "test-motors", fleet, "--robot", "A", "--bus", bus, "--yes", "--no-hand", timeout=120)
    finally:
        plant.terminate()
        plant.communicate(timeout=20)
    assert r.returncode == 1, r.stdout + r.stderr
    lines = r.stdout.splitlines()
    assert any(ln.startswith("FAIL") and "motor right" in ln and "BACKWARDS" in ln for ln in lines), r.stdout
    assert any(ln.startswith("PASS") and "motor left" in ln for ln in lines), r.stdout
    assert any(ln.startswith("PASS") and "watchdog" in ln for ln in lines), r.stdout
