"""``python -m firmware_py``: the firmware's own entry point, without the dualbeacon CLI."""
from __future__ import annotations

import pathlib
import subprocess
import sys

ROOT = pathlib.Path(__file__).resolve().parent.parent


def firmware(*argv: str) -> subprocess.CompletedProcess[str]:
    return subprocess.run([sys.executable, "-m", "firmware_py", *argv], cwd=ROOT, capture_output=True, text=True,
                          timeout=120)


def test_help_lists_the_firmware_options() -> None:
    r = firmware("--help")
    assert r.returncode == 0, r.stderr[-500:]
    assert r.stdout.startswith("usage: dualbeacon-firmware"), r.stdout[:200]
    for option in ("--scenario", "--robot", "--arm", "--sensor-phase-ms", "--spin-us", "--lockstep"):
        assert option in r.stdout, option


def test_a_bad_option_value_is_one_line_and_exit_code_2(tmp_path) -> None:
    """A robot the scenario lacks is a ConfigError: one line naming it, the error's exit code (2)."""
    from tests.sitl_helpers import one_car

    r = firmware("--scenario", str(one_car(tmp_path, "main")), "--robot", "Z", "--no-zenoh", "--bus", "virtual:m")
    assert r.returncode == 2, (r.returncode, r.stderr[-500:])
    assert "dualbeacon-firmware: error:" in r.stderr and "'Z'" in r.stderr, r.stderr[-500:]
    assert "Traceback" not in r.stderr, r.stderr[-800:]
