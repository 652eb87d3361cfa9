"""A car's tree: only the packages a car ships (base/, hal/, comms/, firmware_py/), and its install.

Run as a script with ``--requirements``, it prints the requirements of ``pip install '.[car]'`` (from
pyproject.toml), for the Makefile to fetch their wheels before the tests run.
"""
from __future__ import annotations

import os
import pathlib
import shutil
import subprocess
import sys
import tomllib

ROOT = pathlib.Path(__file__).resolve().parent.parent
CAR_PACKAGES = ("base", "hal", "comms", "firmware_py")
CAR_FILES = ("pyproject.toml", "README.md", "LICENSE")
WHEELHOUSE = pathlib.Path(sys.prefix) / "wheelhouse"
#: What a car must never get: the desktop tools and the simulator.
DESKTOP = ("matplotlib", "mcap", "tqdm", "jsonschema", "orjson", "foxglove", "tools", "sim_plant")


def car_requirements() -> list[str]:
    """The requirement strings of ``.[car]``: the project's dependencies and its ``car`` extra."""
    project = tomllib.loads((ROOT / "pyproject.toml").read_text())["project"]
    return [*project["dependencies"], *project["optional-dependencies"]["car"]]


def build_tree(dest: pathlib.Path) -> pathlib.Path:
    """Copy the car's packages and the packaging files into ``dest``; return it."""
    dest.mkdir(parents=True, exist_ok=True)
    for pkg in CAR_PACKAGES:
        shutil.copytree(ROOT / pkg, dest / pkg, ignore=shutil.ignore_patterns("__pycache__", "*.nbi", "*.nbc"))
    for f in CAR_FILES:
        shutil.copy2(ROOT / f, dest / f)
    return dest


def install(tree: pathlib.Path, venv: pathlib.Path, wheelhouse: pathlib.Path = WHEELHOUSE) -> pathlib.Path:
    """A fresh virtual environment with ``pip install '<tree>[car]'`` from the local wheelhouse only.

    Returns
    -------
    pathlib.Path
        The environment's python.
    """
    subprocess.run([sys.executable, "-m", "venv", str(venv)], check=True)
    py = venv / "bin" / "python"
    env = dict(os.environ, PIP_DISABLE_PIP_VERSION_CHECK="1")
    r = subprocess.run([str(py), "-m", "pip", "install", "-q", "--no-index", "--find-links", str(wheelhouse),
                        f"{tree}[car]"], capture_output=True, text=True, env=env, cwd=str(venv))
    if r.returncode:
        raise RuntimeError(f"pip install of the car's tree failed:\n{r.stdout[-2000:]}\n{r.stderr[-4000:]}")
    return py


if __name__ == "__main__":
    if sys.argv[1:] != ["--requirements"]:
        sys.exit("usage: python tests/car_tree.py --requirements")
    print(" ".join(car_requirements()))
