"""``dualbeacon car install``: the systemd units of one car, checked by ``systemd-analyze verify``."""
from __future__ import annotations

import pathlib
import shutil
import subprocess
import sys

import pytest

from tests.sitl_helpers import PAPER, one_car

ROOT = pathlib.Path(__file__).resolve().parent.parent
ANALYZE = shutil.which("systemd-analyze")


def install(*argv: str) -> subprocess.CompletedProcess[str]:
    return subprocess.run([sys.executable, "-m", "tools.cli", "car", "install", *argv], cwd=ROOT, capture_output=True,
                          text=True, timeout=60)


def verify(*units: pathlib.Path) -> subprocess.CompletedProcess[str]:
    assert ANALYZE is not None
    return subprocess.run([ANALYZE, "verify", *map(str, units)], capture_output=True, text=True, timeout=60)


def test_units_hold_what_a_real_time_service_needs(tmp_path) -> None:
    out = tmp_path / "units"
    r = install(str(PAPER / "first_order_undirected.yaml"), "--robot", "B", "--out", str(out), "--insecure",
                "--can", "can1", "--bitrate", "1000000", "--recorder", "--cpus", "2,3")
    assert r.returncode == 0, r.stderr[-800:]
    net = (out / "80-dualbeacon-can1.network").read_text()
    assert "Name=can1" in net and "BitRate=1000000" in net and "RestartSec=" in net
    fw = (out / "dualbeacon-firmware-B.service").read_text()
    for line in ("Type=notify", "WatchdogSec=1s", "Restart=on-failure", "CPUSchedulingPolicy=fifo", "LimitRTPRIO=",
                 "CPUAffinity=2 3", "LimitMEMLOCK=infinity", "StandardOutput=journal", "--mlock", "--robot B",
                 "socketcan:can1"):
        assert line in fw, line
    assert (out / "dualbeacon-recorder-B.service").exists()


def test_a_robot_the_scenario_lacks_is_one_line(tmp_path) -> None:
    r = install(str(PAPER / "first_order_undirected.yaml"), "--robot", "Z", "--out", str(tmp_path), "--insecure")
    assert r.returncode == 2 and "'Z'" in r.stderr and "Traceback" not in r.stderr, r.stderr[-800:]


@pytest.mark.skipif(ANALYZE is None, reason="systemd-analyze is not installed (apt-get install systemd)")
def test_generated_units_pass_systemd_analyze_verify(tmp_path) -> None:
    out = tmp_path / "units"
    for extra in ([], ["--can-oneshot"]):
        r = install(str(one_car(tmp_path, "units")), "--robot", "A", "--out", str(out), "--insecure", "--recorder",
                    *extra)
        assert r.returncode == 0, r.stderr[-800:]
    units = sorted(out.glob("*.service"))
    assert len(units) == 3, units
    v = verify(*units)
    assert v.returncode == 0 and not v.stderr.strip(), v.stderr
    # and verify does find a fault in a unit: a broken copy is reported
    bad = tmp_path / "dualbeacon-broken.service"
    bad.write_text((out / "dualbeacon-firmware-A.service").read_text().replace("Type=notify", "Type=notifyy"))
    assert "notifyy" in verify(bad).stderr
