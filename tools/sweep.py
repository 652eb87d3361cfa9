"""``dualbeacon sweep SPEC.yaml --out DIR``: many in-process runs of one scenario over a grid of changes.

A spec names a base scenario and a grid of dotted scenario keys, each with its values::

    base: ../scenarios/paper/first_order_undirected.yaml   # relative to the spec file
    grid:
      seed: [0, 1, 2]
      gains.k: [0.5, 1.0, 2.0]
    sample: 5            # optional: a seeded random sample of the product, not all of it
    sample_seed: 0
    duration: 20         # optional: every run's duration [s]

Each run is a ``dualbeacon sim`` without its log: the claims of the paper are evaluated on its ground
truth and become one row of ``DIR/runs.csv`` (the grid values, each claim's figure, ``all_claims_hold``),
written as the run ends, so a killed sweep resumes where it stopped. ``DIR/figures/`` gets one plot
per grid key. Runs go to this machine's cores, or with ``--cluster tcp://HOST:PORT`` to a Dask
distributed scheduler (Dask: pure Python, one ``pip install``, and its scheduler and workers are
plain processes; Ray would bring its own object store and a much larger runtime for what is here a
map over independent runs).
"""
from __future__ import annotations

import argparse
import copy
import csv
import hashlib
import itertools
import json
import os
import pathlib
import sys
from concurrent.futures import Future, ProcessPoolExecutor, as_completed
from dataclasses import dataclass
from typing import Any, Iterator, Mapping

import numpy as np
import yaml

from base.config import load_scenario, parse_scenario
from base.errors import ConfigError

SPEC_KEYS = ("base", "grid", "sample", "sample_seed", "duration", "description")
CLAIMS = "__claims"   # a row's claim descriptions, kept in DIR/claims.json rather than the table


@dataclass(frozen=True)
class Run:
    """One point of the grid: its id (a hash of its values, stable across resumes) and the values."""

    id: str
    values: tuple[tuple[str, Any], ...]


@dataclass(frozen=True)
class Spec:
    path: str
    base_path: pathlib.Path
    base_doc: dict[str, Any]
    grid: tuple[tuple[str, tuple[Any, ...]], ...]
    sample: int | None
    sample_seed: int
    duration_s: float | None


def set_dotted(doc: dict[str, Any], key: str, value: Any, source: str) -> None:
    """Set ``a.b.c`` (an integer part indexes a list) in a scenario document, in place.

    Raises
    ------
    ConfigError
        When a part of the key does not exist in the base scenario (other than the last, which may be new).
    """
    parts = key.split(".")
    node: Any = doc
    for i, part in enumerate(parts[:-1]):
        where = ".".join(parts[:i + 1])
        if isinstance(node, list) and part.isdigit() and int(part) < len(node):
            node = node[int(part)]
        elif isinstance(node, dict):
            node = node.setdefault(part, {})
        else:
            raise ConfigError(source, f"grid.{key}", f"a key of the base scenario ('{where}' is not a mapping or "
                              "a list index)")
        if not isinstance(node, (dict, list)):
            raise ConfigError(source, f"grid.{key}", f"a key of the base scenario ('{where}' is a value)")
    last = parts[-1]
    if isinstance(node, list):
        if not (last.isdigit() and int(last) < len(node)):
            raise ConfigError(source, f"grid.{key}", "a list index within the base scenario's list", last)
        node[int(last)] = value
    else:
        node[last] = value


def load_spec(path: str | pathlib.Path) -> Spec:
    """Read and check a sweep spec; every grid point must give a valid scenario.

    Raises
    ------
    ConfigError
        Naming the spec file (or the base scenario) and the field.
    """
    p = pathlib.Path(path)
    try:
        doc = yaml.safe_load(p.read_text())
    except OSError as exc:
        raise ConfigError(str(p), "(file)", "a readable sweep spec", exc.strerror) from None
    except yaml.YAMLError as exc:
        raise ConfigError(str(p), "(file)", "valid YAML", str(exc)) from None
    if not isinstance(doc, dict):
        raise ConfigError(str(p), "(top level)", "a mapping with base: and grid:", type(doc).__name__)
    for k in doc:
        if k not in SPEC_KEYS:
            raise ConfigError(str(p), str(k), f"one of {', '.join(SPEC_KEYS)}", k)
    if not isinstance(doc.get("base"), str):
        raise ConfigError(str(p), "base", "the path of a scenario file", doc.get("base"))
    base_path = (p.parent / doc["base"]).resolve()
    load_scenario(base_path)   # the base itself is valid
    base_doc = yaml.safe_load(base_path.read_text())
    grid = doc.get("grid")
    if not isinstance(grid, dict) or not grid:
        raise ConfigError(str(p), "grid", "a mapping of dotted scenario keys to lists of values", grid)
    for k, vals in grid.items():
        if not isinstance(vals, list) or not vals:
            raise ConfigError(str(p), f"grid.{k}", "a non-empty list of values", vals)
    sample = doc.get("sample")
    if sample is not None and (isinstance(sample, bool) or not isinstance(sample, int) or sample < 1):
        raise ConfigError(str(p), "sample", "a whole number of runs >= 1", sample)
    seed = doc.get("sample_seed", 0)
    if isinstance(seed, bool) or not isinstance(seed, int) or seed < 0:
        raise ConfigError(str(p), "sample_seed", "an integer >= 0", seed)
    dur = doc.get("duration")
    if dur is not None and (isinstance(dur, bool) or not isinstance(dur, (int, float)) or not dur > 0):
        raise ConfigError(str(p), "duration", "a positive number of seconds", dur)
    spec = Spec(str(p), base_path, base_doc, tuple((str(k), tuple(v)) for k, v in grid.items()), sample, seed,
                None if dur is None else float(dur))
    for run in runs_of(spec):
        scenario_of(spec, run)   # fail before any run, naming the grid point
    return spec


def runs_of(spec: Spec) -> list[Run]:
    """Every grid point (the product of the values), or the spec's seeded sample of them, in order."""
    keys = [k for k, _ in spec.grid]
    points = [tuple(zip(keys, vals)) for vals in itertools.product(*(v for _, v in spec.grid))]
    if spec.sample is not None and spec.sample < len(points):
        pick = np.random.Generator(np.random.PCG64(spec.sample_seed)).choice(len(points), spec.sample, replace=False)
        points = [points[i] for i in sorted(pick)]
    return [Run(hashlib.sha1(json.dumps(pt, sort_keys=True, default=str).encode()).hexdigest()[:12], pt)
            for pt in points]


def scenario_of(spec: Spec, run: Run) -> Any:
    """The scenario of one grid point (named ``<base name>[<run id>]``).

    Raises
    ------
    ConfigError
        Naming the spec file, the grid point and the scenario field that its values make wrong.
    """
    doc = copy.deepcopy(spec.base_doc)
    for k, v in run.values:
        set_dotted(doc, k, v, spec.path)
    if spec.duration_s is not None:
        doc["duration"] = spec.duration_s
    doc["name"] = f"{doc.get('name', 'sweep')}[{run.id}]"
    where = f"{spec.path} (grid point {dict(run.values)})"
    return parse_scenario(doc, where)


def evaluate_run(spec: Spec, run: Run) -> dict[str, Any]:
    """Run one grid point in-process and return its table row."""
    from tools.claims import Series, evaluate
    from tools.simulate import run_simulation

    sc = scenario_of(spec, run)
    res = run_simulation(sc)
    series = Series(res["t_s"], res["x_m"], res["v_m_s"], res["pitch_rad"], res["fallen"], res["saturated_fraction"])
    claims = evaluate(sc, series)
    row: dict[str, Any] = {"run": run.id, **{k: v for k, v in run.values}}
    for c in claims:
        row[c.key] = c.measured
    row["all_claims_hold"] = all(c.ok is not False for c in claims)
    row[CLAIMS] = {c.key: {"paper": c.paper, "limit": c.limit, "unit": c.unit} for c in claims}
    return row


def _read_done(path: pathlib.Path) -> dict[str, dict[str, str]]:
    if not path.exists():
        return {}
    with path.open(newline="") as f:
        return {r["run"]: r for r in csv.DictReader(f) if r.get("run")}


def _local(spec: Spec, todo: list[Run], workers: int) -> Iterator[dict[str, Any]]:
    import multiprocessing as mp

    with ProcessPoolExecutor(max_workers=workers, mp_context=mp.get_context("spawn")) as pool:
        futs: list[Future] = [pool.submit(evaluate_run, spec, r) for r in todo]
        for f in as_completed(futs):
            yield f.result()


def _cluster(spec: Spec, todo: list[Run], address: str) -> Iterator[dict[str, Any]]:
    from distributed import Client, as_completed as dask_completed

    with Client(address, timeout="30s") as client:
        futs = [client.submit(evaluate_run, spec, r, pure=False) for r in todo]
        for f in dask_completed(futs):
            yield f.result()


def run_sweep(spec: Spec, out: pathlib.Path, *, workers: int | None = None, cluster: str | None = None,
              progress: bool = True) -> pathlib.Path:
    """Run every grid point not yet in ``out/runs.csv``, then rewrite the table in grid order.

    Returns
    -------
    pathlib.Path
        The table.
    """
    from tqdm import tqdm

    out.mkdir(parents=True, exist_ok=True)
    table = out / "runs.csv"
    runs = runs_of(spec)
    done = _read_done(table)
    todo = [r for r in runs if r.id not in done]
    rows: dict[str, dict[str, Any]] = dict(done)
    bar = tqdm(total=len(runs), initial=len(runs) - len(todo), unit="run", desc="sweep", disable=not progress,
               file=sys.stderr)
    results = _cluster(spec, todo, cluster) if cluster else _local(spec, todo, workers or os.cpu_count() or 1)
    for row in results:   # the table is rewritten (atomically) as each run ends: a kill loses only runs under way
        claims = row.pop(CLAIMS)
        known = json.loads((out / "claims.json").read_text()) if (out / "claims.json").exists() else {}
        if set(claims) - set(known):
            (out / "claims.json").write_text(json.dumps({**known, **claims}, indent=1))
        rows[row["run"]] = row
        _write_table(table, [rows[r.id] for r in runs if r.id in rows])
        bar.update(1)
    bar.close()
    _write_table(table, [rows[r.id] for r in runs])
    return table


def _write_table(path: pathlib.Path, rows: list[Mapping[str, Any]]) -> None:
    cols: list[str] = []
    for r in rows:
        cols += [c for c in r if c not in cols]
    tmp = path.with_suffix(".csv.tmp")
    with tmp.open("w", newline="") as f:
        w = csv.DictWriter(f, cols)
        w.writeheader()
        for r in rows:
            w.writerow({c: _cell(r.get(c, "")) for c in cols})
    os.replace(tmp, path)


def _cell(v: Any) -> str:
    if isinstance(v, float):
        return repr(v)
    return str(v)


def add_arguments(p: argparse.ArgumentParser) -> None:
    p.add_argument("spec", help="sweep spec YAML (base: a scenario, grid: dotted keys -> lists of values)")
    p.add_argument("--out", required=True, help="output directory: runs.csv, figures/ (a rerun resumes it)")
    p.add_argument("--workers", type=int, default=None, help="local processes (default: this machine's cores)")
    p.add_argument("--cluster", default=None, metavar="tcp://HOST:PORT",
                   help="run on this Dask distributed scheduler instead of local processes")
    p.add_argument("--no-figures", action="store_true", help="skip the figures")
    p.add_argument("--quiet", action="store_true", help="no progress bar")


def main(args: argparse.Namespace) -> int:
    spec = load_spec(args.spec)
    if args.workers is not None and args.workers < 1:
        raise ConfigError("command line", "--workers", "a whole number >= 1", args.workers)
    out = pathlib.Path(args.out)
    table = run_sweep(spec, out, workers=args.workers, cluster=args.cluster, progress=not args.quiet)
    if not args.no_figures:
        from tools.sweepfig import draw_sweep

        draw_sweep(table, [k for k, _ in spec.grid], out / "figures")
    with table.open(newline="") as f:
        rows = list(csv.DictReader(f))
    held = sum(r["all_claims_hold"] == "True" for r in rows)
    print(f"dualbeacon sweep: {len(rows)} runs, all claims hold in {held}; wrote {table}")
    return 0
