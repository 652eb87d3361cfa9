"""The robustness map (issue 27): per car parameter, the range of plant truth where the claims hold."""
from __future__ import annotations

import csv

import pytest

from base.errors import ConfigError
from tests.sitl_helpers import PAPER, cli
from tools.robustness import SPECS, Point, Row, specs_in


def _row(*pts: tuple[float, bool]) -> Row:
    return Row("body_mass_kg", 0.9, tuple(Point(f, ok, () if ok else ("max_pitch",), 0.5 if ok else 2.0)
                                          for f, ok in pts))


def test_the_held_range_is_the_unbroken_run_around_the_model():
    r = _row((0.25, True), (0.5, False), (0.7, True), (1.0, True), (1.5, True), (2.0, False), (4.0, True))
    assert r.held_range() == (0.7, 1.5)          # the held points past a failure do not count
    lo, hi = r.first_failures()
    assert (lo.factor, hi.factor) == (0.5, 2.0) and lo.failed == ("max_pitch",)
    assert _row((0.5, True), (1.0, True)).first_failures() == (None, None)
    assert _row((0.5, True), (1.0, False)).held_range() is None


def test_the_shipped_specs_sweep_one_truth_key_each_through_the_models_value():
    keys = {p.stem for p in specs_in(SPECS)}
    assert keys == {"body_mass_kg", "com_height_m", "body_inertia_kg_m2", "wheel_radius_m", "torque_max_nm",
                    "current_lag_s", "friction_nm_s_rad", "imu_height_m", "gyro_noise_rad_s"}


def test_a_spec_without_the_models_value_is_refused(tmp_path):
    (tmp_path / "m.yaml").write_text(f"base: {PAPER / 'first_order_undirected.yaml'}\n"
                                     "grid:\n  truth.body_mass_kg: [1.0, 1.2]\n")
    with pytest.raises(ConfigError, match="includes the model's own"):
        specs_in(tmp_path)
    (tmp_path / "m.yaml").write_text(f"base: {PAPER / 'first_order_undirected.yaml'}\n"
                                     "grid:\n  gains.k: [1.0, 2.0]\n")
    with pytest.raises(ConfigError, match=r"truth\.<parameter>"):
        specs_in(tmp_path)


@pytest.mark.slow
def test_the_command_writes_the_map_its_table_and_figure(tmp_path):
    """Two parameters, two points each, short runs: one row per point, factors of the model's value, a
    falling car (torque limit a twentieth) failing its claims, and the figure."""
    specs = tmp_path / "specs"
    specs.mkdir()
    base = PAPER / "first_order_undirected.yaml"
    (specs / "torque.yaml").write_text(f"base: {base}\nduration: 4\ngrid:\n  truth.motor.torque_max_nm: [0.4, 0.02]\n")
    (specs / "lag.yaml").write_text(f"base: {base}\nduration: 4\ngrid:\n  truth.motor.current_lag_s: [0.002, 0.004]\n")
    r = cli("robustness", "--out", tmp_path / "out", "--specs", specs, "--workers", "1", "--quiet", timeout=300)
    assert r.returncode == 0, r.stderr[-2000:]
    with (tmp_path / "out" / "robustness.csv").open(newline="") as f:
        rows = list(csv.DictReader(f))
    got = {(x["parameter"], round(float(x["truth_factor"]), 9)) for x in rows}
    assert got == {("motor.torque_max_nm", 1.0), ("motor.torque_max_nm", 0.05), ("motor.current_lag_s", 1.0),
                   ("motor.current_lag_s", 2.0)}
    weak = next(x for x in rows if round(float(x["truth_factor"]), 9) == 0.05)
    assert weak["all_claims_hold"] == "False" and "fallen_cars" in weak["failed_claims"].split(), weak
    assert (tmp_path / "out" / "robustness.png").stat().st_size > 10_000
    assert "| `motor.torque_max_nm` | 0.4 |" in (tmp_path / "out" / "robustness.md").read_text()
