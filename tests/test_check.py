"""``dualbeacon check`` and base/scenario.schema.json: the schema describes what the loader accepts."""
from __future__ import annotations

import copy
import json
import pathlib
from dataclasses import fields

import pytest
import yaml

from base.config import TOP_KEYS, Controller, Gains, Limits, Rates, parse_scenario
from base.errors import ConfigError
from tests.sitl_helpers import PAPER, cli
from tools.cmd_check import SCHEMA_PATH, schema_problems

SCHEMA = json.loads(SCHEMA_PATH.read_text())
BASE = yaml.safe_load((PAPER / "first_order_undirected.yaml").read_text())


def test_the_schema_is_valid_and_every_shipped_scenario_meets_it():
    import jsonschema

    jsonschema.Draft202012Validator.check_schema(SCHEMA)
    for p in sorted(PAPER.glob("*.yaml")):
        assert schema_problems(yaml.safe_load(p.read_text()), str(p)) == [], p


def test_the_schema_knows_exactly_the_loaders_keys():
    from base.car import SECTIONS, CarModel
    from sim_plant.params import TRUTH_SECTIONS, CarTruth

    props = SCHEMA["properties"]
    assert set(props) == set(TOP_KEYS)
    for block, cls in (("rates", Rates), ("gains", Gains), ("controller", Controller), ("limits", Limits)):
        assert set(props[block]["properties"]) == {f.name for f in fields(cls)}, block
    for block, flat_cls, sections in (("car", CarModel, SECTIONS), ("truth", CarTruth, TRUTH_SECTIONS)):
        got = props[block]["properties"]
        inner = {f"{s}.{k}" for s, keys in sections.items() for k in keys}
        assert {f"{s}.{k}" for s in sections for k in got[s]["properties"]} == inner, block
        nested = {v for keys in sections.values() for v in keys.values()}
        assert set(got) - set(sections) == {f.name for f in fields(flat_cls)} - nested, block
    robot = props["robots"]["items"]["properties"]
    assert set(robot) == {"id", "offset", "x0", "node_id", "car", "truth"}


@pytest.mark.parametrize("change,field", [
    ({"gains": {"kk": 1}}, "gains.kk"), ({"observer": "third_order"}, "observer"),
    ({"robots": [{"id": "A", "offset": "four"}]}, "robots[0].offset"), ({"noise": "on"}, "noise"),
    ({"car": {"motor": {"gain_mismatch": 0.1}}}, "car.motor.gain_mismatch"), ({"limits": {"fault_pitch_rad": 2.0}},
                                                                               "limits.fault_pitch_rad"),
    ({"truth_spread": {"body_mass_kg": 0.9}}, "truth_spread.body_mass_kg"), ({"duration": 0}, "duration"),
])
def test_schema_and_loader_name_the_same_field(change, field):
    doc = {**copy.deepcopy(BASE), **change}
    with pytest.raises(ConfigError) as ei:
        parse_scenario(doc, "x.yaml")
    assert ei.value.field == field
    assert field in [p.field for p in schema_problems(doc, "x.yaml")]


def test_check_lists_every_problem_at_once(tmp_path):
    bad = {**copy.deepcopy(BASE), "observer": "third_order", "gains": {"k": -1}, "seed": -2}
    p = tmp_path / "bad.yaml"
    p.write_text(yaml.safe_dump(bad))
    r = cli("check", p, PAPER / "speed_sync.yaml")
    assert r.returncode == 2 and "Traceback" not in r.stderr
    lines = r.stdout.splitlines()
    assert {ln.split("field '")[1].split("'")[0] for ln in lines if "field '" in ln} == {"observer", "gains.k", "seed"}
    assert any(ln.endswith("speed_sync.yaml: ok") for ln in lines)
    # a semantic problem the schema cannot see comes from the loader
    sem = {**copy.deepcopy(BASE), "rates": {"control_hz": 200, "beacon_hz": 30}}
    p.write_text(yaml.safe_dump(sem))
    r = cli("check", p)
    assert r.returncode == 2 and "field 'rates.control_hz'" in r.stdout
