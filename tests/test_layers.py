"""The import contract of pyproject.toml (docs/architecture.md) holds, and would catch a breach:
a copy of the tree with one function-level upward import fails ``lint-imports``."""
from __future__ import annotations

import os
import pathlib
import shutil
import subprocess
import sys

import pytest

ROOT = pathlib.Path(__file__).resolve().parent.parent
LINT = pathlib.Path(sys.executable).with_name("lint-imports")
PACKAGES = ("base", "hal", "comms", "firmware_py", "sim_plant", "tools")


def _lint(tree: pathlib.Path) -> subprocess.CompletedProcess:
    env = dict(os.environ, PYTHONPATH=str(tree))
    return subprocess.run([str(LINT), "--no-cache"], cwd=tree, env=env, capture_output=True, text=True, timeout=120)


@pytest.fixture()
def tree(tmp_path):
    for p in PACKAGES:
        shutil.copytree(ROOT / p, tmp_path / p, ignore=shutil.ignore_patterns("__pycache__"))
    shutil.copy2(ROOT / "pyproject.toml", tmp_path)
    return tmp_path


@pytest.mark.parametrize("module,line,contract", [
    ("hal/frames.py", "    from tools import cli", "layers"),
    ("firmware_py/model.py", "    import sim_plant.physics", "layers"),
    ("sim_plant/nodes.py", "    from firmware_py import core", "layers"),
    ("comms/neighbours.py", "    import hal.frames", "layers"),
    ("base/errors.py", "    import comms.messages", "layers"),
    ("comms/session.py", "    import can", "only hal talks to python-can"),
    ("firmware_py/safety.py", "    import matplotlib", "a car's install holds none of the desktop tools"),
])
def test_lint_imports_catches_a_function_level_breach(tree, module, line, contract):
    assert _lint(tree).returncode == 0
    with (tree / module).open("a") as f:
        f.write(f"\n\ndef _breach() -> None:\n{line}\n")
    r = _lint(tree)
    assert r.returncode != 0, r.stdout
    broken = [ln for ln in r.stdout.splitlines() if ln.endswith("BROKEN")]
    assert len(broken) == 1 and broken[0].startswith(contract), r.stdout
