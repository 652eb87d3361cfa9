"""What the node-side tests need: node itself and packages in ``tests/js/node_modules``."""
from __future__ import annotations

import pathlib
import shutil

import pytest

JS = pathlib.Path(__file__).resolve().parent / "js"


def need_node(*packages: str) -> str:
    """The path of ``node``; skips the test when node or one of ``packages`` is missing."""
    node = shutil.which("node")
    if node is None:
        pytest.skip("node is not installed (CI installs nodejs; run tests/js/setup.sh)")
    for pkg in packages:
        if not (JS / "node_modules" / pkg).is_dir():
            pytest.skip(f"tests/js/node_modules/{pkg} is missing: run tests/js/setup.sh (needs the npm registry)")
    return node
