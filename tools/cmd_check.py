"""``dualbeacon check FILE...``: every problem of each scenario file at once, then the loader's verdict.

The structure is checked against ``base/scenario.schema.json`` (JSON Schema 2020-12, which editors with
a YAML language server can also use: ``# yaml-language-server: $schema=<path>/base/scenario.schema.json``),
listing every wrong field, each in the loader's form (file, field, what was expected). Then the loader
itself (``base.config.load_scenario``, and the plant's truth) runs, for what a schema cannot say: rates
that divide, ids that exist, speeds within the limits.
"""
from __future__ import annotations

import argparse
import json
import pathlib
from collections import deque
from typing import Any, Iterable

import yaml

from base.config import load_scenario
from base.errors import ConfigError

SCHEMA_PATH = pathlib.Path(__file__).resolve().parent.parent / "base" / "scenario.schema.json"


def field_name(path: Iterable[Any]) -> str:
    """A JSON Schema error path as the loader names fields: ``robots[1].car.motor``."""
    out = ""
    for part in path:
        out += f"[{part}]" if isinstance(part, int) else (f".{part}" if out else str(part))
    return out or "(top level)"


def schema_problems(doc: Any, source: str) -> list[ConfigError]:
    """Every place ``doc`` breaks the scenario schema, as ConfigErrors naming ``source`` and the field."""
    import jsonschema

    validator = jsonschema.Draft202012Validator(json.loads(SCHEMA_PATH.read_text()))
    out = []
    for e in sorted(validator.iter_errors(doc), key=lambda e: [str(p) for p in e.absolute_path]):
        path = deque(e.absolute_path)
        if e.validator == "additionalProperties" and isinstance(e.instance, dict):
            known = set(e.schema.get("properties", {}))
            for extra in sorted(k for k in e.instance if k not in known):
                out.append(ConfigError(source, field_name([*path, extra]), f"one of the known fields {sorted(known)}",
                                       extra))
            continue
        out.append(ConfigError(source, field_name(path), _expected(e.validator, e.validator_value, e.message),
                               e.instance if not isinstance(e.instance, (dict, list)) else None))
    return out


def _expected(kind: str, value: Any, message: str) -> str:
    """What a schema rule asks for, in the loader's words."""
    bounds = {"minimum": ">=", "maximum": "<=", "exclusiveMinimum": ">", "exclusiveMaximum": "<"}
    if kind in bounds:
        return f"a number {bounds[kind]} {value}"
    if kind == "type":
        return f"a value of type {' or '.join(value) if isinstance(value, list) else value}"
    if kind == "enum":
        return f"one of {', '.join(map(str, value))}"
    if kind == "pattern":
        return f"a string matching {value}"
    if kind in ("minItems", "maxItems"):
        return f"{'at least' if kind == 'minItems' else 'at most'} {value} items"
    return message


def check_file(path: str) -> list[ConfigError]:
    """The schema's problems with ``path`` or, when there are none, the loader's first."""
    try:
        doc = yaml.safe_load(pathlib.Path(path).read_text())
    except (OSError, yaml.YAMLError):
        doc = None
    # a fleet file, or a scenario built on one, is checked by its own loader (base.fleet)
    fleet_kind = isinstance(doc, dict) and (doc.get("kind") == "fleet" or "fleet_file" in doc)
    problems = schema_problems(doc, path) if doc is not None and not fleet_kind else []
    if problems:
        return problems
    try:
        from sim_plant.params import truths_for

        truths_for(load_scenario(path))
    except ConfigError as exc:
        return [exc]
    return []


def add_arguments(p: argparse.ArgumentParser) -> None:
    p.add_argument("files", nargs="+", help="scenario YAML files")


def main(args: argparse.Namespace) -> int:
    bad = 0
    for f in args.files:
        problems = check_file(f)
        for e in problems:
            print(f"dualbeacon check: {e}")
        if not problems:
            print(f"dualbeacon check: {f}: ok")
        bad += bool(problems)
    return 2 if bad else 0
