"""``make bench``: run every ``bench/bench_*.py`` and print each figure beside its baseline.

A bench module defines ``run() -> list[Figure]``. Each figure is measured in
the same run as its baseline, so the ratio is meaningful on a noisy machine.
"""
from __future__ import annotations

import argparse
import importlib.util
import pathlib
import sys
from dataclasses import dataclass

from tools import single_threaded_blas

single_threaded_blas()  # as the dualbeacon command does: the figures are what a user's run gets


@dataclass(frozen=True)
class Figure:
    """One benchmark figure.

    Parameters
    ----------
    name : str
        What was measured, e.g. ``sim 3 cars 40 s``.
    value : float
        The measurement.
    unit : str
        Its unit, e.g. ``x real time``, ``ms``, ``msg/s``.
    baseline_name : str, optional
        What it is compared with, measured in the same run.
    baseline_value : float, optional
        The baseline's value in the same unit.
    target : str, optional
        The target in words, e.g. ``>= 50``.
    ok : bool or None, optional
        Whether the target is met (None when there is no target).
    """

    name: str
    value: float
    unit: str
    baseline_name: str = ""
    baseline_value: float | None = None
    target: str = ""
    ok: bool | None = None

    @property
    def ratio(self) -> float | None:
        if self.baseline_value in (None, 0):
            return None
        return self.value / self.baseline_value


def _fmt(v: float | None) -> str:
    if v is None:
        return "-"
    if v == 0 or 1e-3 <= abs(v) < 1e6:
        return f"{v:.4g}"
    return f"{v:.3e}"


def print_table(figures: list[Figure]) -> None:
    rows = [("figure", "value", "unit", "baseline (same run)", "base value", "ratio", "target", "")]
    for f in figures:
        rows.append((f.name, _fmt(f.value), f.unit, f.baseline_name or "-", _fmt(f.baseline_value),
                     _fmt(f.ratio), f.target or "-", {True: "ok", False: "MISS", None: ""}[f.ok]))
    widths = [max(len(r[i]) for r in rows) for i in range(len(rows[0]))]
    for i, r in enumerate(rows):
        print("  ".join(c.ljust(w) for c, w in zip(r, widths)).rstrip())
        if i == 0:
            print("  ".join("-" * w for w in widths))


def main(argv: list[str] | None = None) -> int:
    ap = argparse.ArgumentParser(prog="make bench", description=__doc__.splitlines()[0])
    ap.add_argument("-k", default="", help="run only bench modules whose name contains this")
    args = ap.parse_args(argv)
    root = pathlib.Path(__file__).resolve().parent.parent / "bench"
    figures: list[Figure] = []
    for path in sorted(root.glob("bench_*.py")):
        if args.k and args.k not in path.stem:
            continue
        print(f"== {path.stem}", flush=True)
        spec = importlib.util.spec_from_file_location(path.stem, path)
        mod = importlib.util.module_from_spec(spec)
        assert spec.loader is not None
        spec.loader.exec_module(mod)
        got = mod.run()
        print_table(got)
        figures.extend(got)
        print(flush=True)
    print("== all figures")
    print_table(figures)
    return 0


if __name__ == "__main__":
    sys.exit(main())
