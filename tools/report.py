"""``dualbeacon report DIR [DIR ...]``: the paper's claims beside a run's measured figures.

Reads ``DIR/run.mcap`` (from ``sim`` or ``sitl``; the scenario travels in the log's
metadata), prints one table per run and, given several runs, the claims that compare
them. ``--figures`` also redraws the paper's figures from the log.
"""
from __future__ import annotations

import argparse
import json
import pathlib
import sys

from tools.claims import Claim, compare, evaluate
from tools.runlog import read_run


def add_arguments(p: argparse.ArgumentParser) -> None:
    p.add_argument("runs", nargs="+", help="run directories (or run.mcap files)")
    p.add_argument("--figures", action="store_true", help="(re)draw the figures from the log into DIR/figures/")
    p.add_argument("--json", action="store_true", help="print the claims as JSON instead of a table")


def _fmt(v: float | None) -> str:
    return "-" if v is None else f"{v:.4g}"


def print_claims(title: str, claims: list[Claim], file=sys.stdout) -> None:
    print(f"\n{title}", file=file)
    rows = [("claim", "the paper says", "measured", "limit", "unit", "")]
    for c in claims:
        rows.append((c.key, c.paper, _fmt(c.measured), _fmt(c.limit), c.unit,
                     {True: "ok", False: "FAIL", None: ""}[c.ok]))
    w = [min(max(len(r[i]) for r in rows), 70) for i in range(6)]
    for i, r in enumerate(rows):
        print("  ".join(str(c)[:70].ljust(w[j]) for j, c in enumerate(r)).rstrip(), file=file)
        if i == 0:
            print("  ".join("-" * x for x in w), file=file)


def main(args: argparse.Namespace) -> int:
    runs = {}
    failed = 0
    out: dict[str, list[dict[str, object]]] = {}
    for d in args.runs:
        data = read_run(d)
        claims = evaluate(data.scenario, data.series)
        runs[data.scenario.name] = (data.scenario, data.series)
        failed += sum(c.ok is False for c in claims)
        out[str(d)] = [c.as_dict() for c in claims]
        if not args.json:
            print_claims(f"== {d}: {data.scenario.name} ({data.scenario.observer}, "
                         f"{'directed' if data.scenario.topology.directed else 'undirected'}, "
                         f"{len(data.scenario.robots)} cars, {data.scenario.duration_s:g} s)", claims)
        if args.figures:
            from tools.figures import draw_figures

            base = pathlib.Path(d)
            base = base.parent if base.suffix == ".mcap" else base
            paths = draw_figures(data.scenario, data.series, base / "figures")
            if not args.json:
                print(f"figures: {', '.join(str(p) for p in paths)}")
    cross = compare(runs)
    if cross:
        failed += sum(c.ok is False for c in cross)
        out["comparisons"] = [c.as_dict() for c in cross]
        if not args.json:
            print_claims("== comparisons between runs", cross)
    if args.json:
        print(json.dumps(out, indent=2))
    else:
        print(f"\n{'all claims hold' if not failed else f'{failed} claim(s) do not hold'}")
    return 0 if not failed else 1
