"""A firmware that ships alone (issue 21): a tree of only base/, hal/, comms/ and firmware_py/, installed
with ``pip install '.[car]'`` into a fresh environment, holds none of the desktop tools, starts, and
drives the plant: a lockstep SITL whose firmwares run from that install equals ``dualbeacon sim``."""
from __future__ import annotations

import subprocess

import numpy as np
import pytest

from tests.car_tree import DESKTOP, WHEELHOUSE, build_tree, install
from tests.sitl_helpers import PAPER, bus_channel, cli
from tools.runlog import read_run

pytestmark = [pytest.mark.slow, pytest.mark.timeout(600)]


@pytest.fixture(scope="module")
def car_python(tmp_path_factory):
    if not (WHEELHOUSE / ".done").exists():
        pytest.skip(f"no wheelhouse at {WHEELHOUSE}: `make test` fetches it before the tests")
    base = tmp_path_factory.mktemp("car")
    tree = build_tree(base / "tree")
    assert not (tree / "tools").exists() and not (tree / "sim_plant").exists()
    return install(tree, base / "venv")


def test_the_car_install_has_no_desktop_tools_and_starts(car_python):
    probe = ("import importlib.util as u, sys; "
             f"print(','.join(m for m in {DESKTOP!r} if u.find_spec(m)))")
    r = subprocess.run([str(car_python), "-c", probe], capture_output=True, text=True, cwd="/", check=True)
    assert r.stdout.strip() == "", f"a car's install holds desktop packages: {r.stdout}"
    r = subprocess.run([str(car_python), "-m", "firmware_py", "--help"], capture_output=True, text=True, cwd="/")
    assert r.returncode == 0, r.stderr
    assert "--robot" in r.stdout and "--scenario" in r.stdout
    script = car_python.with_name("dualbeacon-firmware")
    r = subprocess.run([str(script), "--scenario", "/nonexistent.yaml", "--robot", "A"], capture_output=True,
                       text=True, cwd="/")
    assert r.returncode == 2 and "/nonexistent.yaml" in r.stderr and "Traceback" not in r.stderr, r.stderr


def test_firmwares_from_the_car_install_drive_the_plant_as_sim_does(car_python, tmp_path):
    from tests.conftest import NETNS_ERROR, PRIVATE_NETNS

    if not PRIVATE_NETNS:
        pytest.skip(f"needs a private network namespace: {NETNS_ERROR}")
    scen = PAPER / "first_order_undirected.yaml"
    r = cli("sitl", scen, "--out", tmp_path / "sitl", "--lockstep", "--duration", "4", "--seed", "3",
            "--bus", bus_channel(), "--no-figures", "--firmware-python", car_python, timeout=300)
    assert r.returncode == 0, r.stderr[-3000:]
    for car in "ABC":   # each firmware ran the car install's code, not the checkout's
        log = (tmp_path / "sitl" / "logs" / f"firmware-{car}.log").read_text()
        assert f"code in {car_python.parent.parent}/lib/" in log, log[-2000:]
    r = cli("sim", scen, "--out", tmp_path / "sim", "--duration", "4", "--seed", "3", "--no-figures", "--quiet")
    assert r.returncode == 0, r.stderr[-3000:]
    a, s = read_run(tmp_path / "sitl").series, read_run(tmp_path / "sim").series
    assert np.array_equal(a.t_s, s.t_s) and len(a.t_s) == 800
    assert np.array_equal(a.x_m, s.x_m) and np.array_equal(a.pitch_rad, s.pitch_rad)
    assert float(np.abs(a.x_m[-1] - a.x_m[0]).max()) > 0.3   # the cars did move


def test_the_launcher_refuses_an_interpreter_without_the_firmware(tmp_path):
    r = cli("sitl", PAPER / "first_order_undirected.yaml", "--out", tmp_path / "o", "--lockstep",
            "--firmware-python", "/bin/false")
    assert r.returncode == 2 and "--firmware-python" in r.stderr and "Traceback" not in r.stderr, r.stderr
