"""The car it really is (issue 27): a plant whose cars differ from the ones their firmwares know."""
from __future__ import annotations

import json

import pytest

from tests.sitl_helpers import cli, write_scenario

pytestmark = pytest.mark.slow


def test_a_heavier_taller_truth_holds_the_formation_and_the_report_shows_it(tmp_path):
    """Mass +20 % and COM height +20 % in the plant only: the paper's first-order claims still hold,
    and the report lists both differences, per car, beside the model."""
    sc = write_scenario(tmp_path, "first_order_undirected", "heavier",
                        truth={"body_mass_kg": 0.9 * 1.2, "com_height_m": 0.07 * 1.2})
    r = cli("sim", sc, "--out", tmp_path / "run", "--no-figures", "--quiet", timeout=300)
    assert r.returncode == 0, r.stderr[-2000:]
    rep = cli("report", tmp_path / "run")
    assert rep.returncode == 0, rep.stdout + rep.stderr     # every claim holds
    lines = [ln.split() for ln in rep.stdout.splitlines() if ln.strip().startswith(("A ", "B ", "C "))]
    got = {(ln[0], ln[1]): ln[-2] for ln in lines if ln[1] in ("body_mass_kg", "com_height_m")}
    assert got == {(c, p): "+20.00" for c in "ABC" for p in ("body_mass_kg", "com_height_m")}, rep.stdout
    js = json.loads(cli("report", tmp_path / "run", "--json").stdout)
    rows = next(iter(js["model_vs_truth"].values()))
    assert {(x["robot"], x["parameter"]) for x in rows} == set(got)


def test_a_run_without_truth_reports_no_difference(tmp_path):
    sc = write_scenario(tmp_path, "first_order_undirected", "nominal", duration=2.0)
    assert cli("sim", sc, "--out", tmp_path / "run", "--no-figures", "--quiet").returncode == 0
    rep = cli("report", tmp_path / "run")
    assert "(truth)" not in rep.stdout
