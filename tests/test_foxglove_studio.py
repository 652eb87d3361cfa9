"""Foxglove itself opens our logs: Foxglove Studio 1.48 in headless Chromium (issue 5).

``tests/js/foxglove_studio/studio.mjs`` boots Foxglove Studio's own ``<App>``
from the ``@foxglove/studio-base`` 1.48.0 bundle on npm (the last open-source
Foxglove, MPL-2.0, published with its web assets) in headless Chromium, opens
an MCAP over a loopback HTTP server with ``docs/foxglove_layout_studio1.json``,
and reports the *player problems* Studio lists in its Problems tab. A channel
whose schema Studio's JSON Schema reader (``parseJsonSchema``) rejects is such
a problem, and Studio then shows no fields of that topic.

Properties:

- a lockstep SITL log and an in-process ``dualbeacon sim`` log open with zero
  problems and no page errors;
- the check can fail: the same harness on a log with one ``["number", "null"]``
  field (what this project wrote before) reports that topic.

Also here, because the browser is slow to set up in CI: a pure-Python port of
Studio's acceptance rules (``_foxglove_parse_rules_port``, a stand-in for the
real reader, named as one) checks every schema the project defines, so the rule
is held even where Chromium or the npm packages are missing.

Needs node, Chromium (``$CHROMIUM`` or ``/usr/bin/chromium``) and
``tests/js/node_modules`` (``tests/js/setup.sh``); the browser tests skip
without them.
"""
from __future__ import annotations

import json
import os
import pathlib
import shutil
import subprocess
from typing import Any

import pytest

from tests.node_helpers import need_node
from tests.sitl_helpers import PAPER, bus_channel, cli
from tools import schemas
from tools.mcaplog import McapLog

ROOT = pathlib.Path(__file__).resolve().parent.parent
JS = ROOT / "tests" / "js"
STUDIO = JS / "foxglove_studio" / "studio.mjs"
LAYOUT = ROOT / "docs" / "foxglove_layout_studio1.json"
SCEN = PAPER / "first_order_undirected.yaml"


# --------------------------------------------------------------------------- rules port (always runs)
_SCALARS = {"boolean", "string", "number", "integer"}


def _foxglove_parse_rules_port(schema: dict[str, Any], where: str) -> list[str]:
    """What Foxglove's ``parseJsonSchema`` would reject in ``schema`` (a port of its rules, not the reader).

    Root and nested objects need ``"type": "object"``; every property needs one
    type *name* (a string, not a list); strings may only carry
    ``contentEncoding: base64``; array items must be a scalar or an object;
    ``oneOf`` is only for integer enums (``const`` alternatives).
    """
    if schema.get("type") != "object":
        return [f"{where}: expected type object, got {schema.get('type')!r}"]
    out: list[str] = []
    for name, prop in schema.get("properties", {}).items():
        at = f"{where}.{name}"
        if "oneOf" in prop:
            if not all(isinstance(a.get("const"), (int, float)) for a in prop["oneOf"]):
                out.append(f"{at}: oneOf alternatives must be numeric consts")
            continue
        t = prop.get("type")
        if t == "object":
            out += _foxglove_parse_rules_port(prop, at)
        elif t == "array":
            item = prop.get("items", {})
            if item.get("type") == "object":
                out += _foxglove_parse_rules_port(item, at + "[]")
            elif not isinstance(item.get("type"), str) or item["type"] not in _SCALARS or "contentEncoding" in item:
                out.append(f"{at}[]: unsupported array item type {item.get('type')!r}")
        elif not isinstance(t, str) or t not in _SCALARS:
            out.append(f"{at}: unsupported type {t!r}")
        elif t == "string" and prop.get("contentEncoding") not in (None, "base64"):
            out.append(f"{at}: unsupported contentEncoding {prop['contentEncoding']!r}")
    return out


def _all_project_schemas() -> list[tuple[str, dict[str, Any]]]:
    out = []
    for fn in schemas.ALL_SCHEMAS:
        name, s = fn()
        out.append((name, json.loads(s) if isinstance(s, bytes) else s))
    for kind in sorted(set(schemas.KIND_BY_MESSAGE.values())):
        out.append(schemas.decoded_kind(kind))
    return out


def test_every_project_schema_passes_foxglove_parse_rules():
    found = _all_project_schemas()
    names = [n for n, _ in found]
    assert {"dualbeacon.PlantState", "dualbeacon.Telemetry", "dualbeacon.can.Imu", "foxglove.SceneUpdate"} <= set(names)
    problems = [p for name, s in found for p in _foxglove_parse_rules_port(s, name)]
    assert problems == []


def test_rules_port_catches_a_type_list():
    bad = {"type": "object", "properties": {"x_m": {"type": ["number", "null"]},
                                            "ok": {"type": "array", "items": {"type": "integer"}}}}
    assert _foxglove_parse_rules_port(bad, "T") == ["T.x_m: unsupported type ['number', 'null']"]


# --------------------------------------------------------------------------- the real Studio (browser)
def _need_studio() -> tuple[str, str]:
    node = need_node("@foxglove/studio-base", "react", "react-dom", "playwright-core")
    chromium = os.environ.get("CHROMIUM") or shutil.which("chromium") or "/usr/bin/chromium"
    if not pathlib.Path(chromium).exists():
        pytest.skip("Chromium is not installed (CI installs Debian's chromium; or set $CHROMIUM)")
    return node, chromium


def _open_in_studio(mcap: pathlib.Path, *extra: str) -> dict[str, Any]:
    node, chromium = _need_studio()
    proc = subprocess.run([node, str(STUDIO), str(mcap), str(LAYOUT), *extra], capture_output=True, text=True,
                          timeout=180, env={**os.environ, "CHROMIUM": chromium})
    assert proc.stdout.strip(), f"studio.mjs printed nothing (rc {proc.returncode}): {proc.stderr[-2000:]}"
    return json.loads(proc.stdout)


@pytest.fixture(scope="module")
def sitl_log(tmp_path_factory) -> pathlib.Path:
    from tests.conftest import NETNS_ERROR, PRIVATE_NETNS

    _need_studio()
    if not PRIVATE_NETNS:
        pytest.skip(f"needs a private network namespace: {NETNS_ERROR}")
    out = tmp_path_factory.mktemp("studio") / "sitl"
    r = cli("sitl", SCEN, "--out", out, "--lockstep", "--duration", "4", "--bus", bus_channel(), "--no-figures",
            "--spawn", "fork", timeout=150)
    assert r.returncode == 0, r.stderr[-3000:]
    return out / "run.mcap"


@pytest.mark.node
@pytest.mark.timeout(300)
def test_studio_opens_a_sitl_log_with_no_problems(sitl_log, tmp_path):
    shot = tmp_path / "studio.png"
    out = _open_in_studio(sitl_log, "--shot", str(shot), "--load-ms", "1000", "--settle-ms", "1500")
    assert out["problems"] == []
    assert out["errors"] == []
    assert any("DURATION" in line for line in out["source"]["text"])
    assert shot.stat().st_size > 20_000  # a real rendering, not a blank page


@pytest.mark.node
@pytest.mark.timeout(300)
def test_studio_opens_a_sim_log_with_no_problems(tmp_path):
    _need_studio()
    r = cli("sim", SCEN, "--out", tmp_path / "sim", "--duration", "3", "--no-figures", "--quiet", timeout=150)
    assert r.returncode == 0, r.stderr[-3000:]
    out = _open_in_studio(tmp_path / "sim" / "run.mcap")
    assert out["problems"] == [] and out["errors"] == []


@pytest.mark.node
@pytest.mark.timeout(300)
def test_studio_check_reports_a_schema_foxglove_cannot_read(tmp_path):
    """The negative control: a type list in one field makes Studio report that topic."""
    _need_studio()
    path = tmp_path / "bad.mcap"
    bad = {"type": "object", "properties": {"timestamp_s": {"type": "number"}, "x_m": {"type": ["number", "null"]}}}
    with McapLog(path) as log:
        log.add_channel("/plant/A/state", "dualbeacon.PlantState", bad)
        log.add_channel("/reference", *schemas.reference())
        for k in range(50):
            log.write("/plant/A/state", 1_000_000_000 + k * 10_000_000, {"timestamp_s": 1 + k / 100, "x_m": k / 100})
            log.write("/reference", 1_000_000_000 + k * 10_000_000, {"timestamp_s": 1 + k / 100, "x_m": 0.0})
    out = _open_in_studio(path)
    first, *rest = out["problems"]
    assert "/plant/A/state (channel 1)" in first and "Unsupported type" in first
    # then one per message of that channel ("without prior channel info"); none for the good /reference
    assert all("channel 1 " in p for p in rest) and not any("/reference" in p for p in out["problems"])
