"""hal's layout: which modules import python-can, and the backend table's modules load only when chosen."""
from __future__ import annotations

import ast
import pathlib
import subprocess
import sys

from hal.backends import BACKENDS, PASSTHROUGH

HAL = pathlib.Path(__file__).resolve().parent.parent / "hal"
# The adapter: the CanBus base (Frame <-> can.Message), the log files, and the backends.
IMPORTS_CAN = {"bus.py", "canlog.py", "backends/virtual.py", "backends/socketcan.py", "backends/passthrough.py",
               "backends/udp_multicast.py"}


def _imports(path: pathlib.Path) -> set[str]:
    out = set()
    for node in ast.walk(ast.parse(path.read_text())):   # function-level imports count too
        if isinstance(node, ast.Import):
            out |= {a.name.split(".")[0] for a in node.names}
        elif isinstance(node, ast.ImportFrom) and node.module and node.level == 0:
            out.add(node.module.split(".")[0])
    return out


def test_only_the_adapter_and_backend_modules_import_can() -> None:
    found = {p.relative_to(HAL).as_posix() for p in HAL.rglob("*.py") if "can" in _imports(p)}
    assert found == IMPORTS_CAN


def test_every_backend_of_the_table_is_a_module_of_its_own() -> None:
    for row in (*BACKENDS.values(), PASSTHROUGH):
        assert (HAL / "backends" / f"{row.module.rsplit('.', 1)[1]}.py").is_file(), row
    assert len({row.module for row in BACKENDS.values()}) == len(BACKENDS)


def test_a_backend_module_is_imported_only_when_chosen() -> None:
    code = ("import sys\nfrom hal.bus import open_bus\nfrom hal import codec\n"
            "with open_bus({'interface': 'virtual', 'channel': 'layout-test'}) as bus:\n"
            "    print(type(bus).__name__)\n"
            "print(sorted(m for m in sys.modules if m.startswith('hal.backends.')))\n")
    out = subprocess.run([sys.executable, "-c", code], capture_output=True, text=True, timeout=60, check=True)
    name, loaded = out.stdout.splitlines()
    assert name == "VirtualBus"
    assert loaded == "['hal.backends.virtual']"
