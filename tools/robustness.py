"""``dualbeacon robustness --out DIR``: the range of plant truth, per physical parameter, where the paper's
claims still hold while every firmware keeps the nominal car.

Each spec under ``scenarios/sweeps/robustness/`` is a ``dualbeacon sweep`` spec over one ``truth.<key>``
(the plant's value; the firmware's car is the base scenario's). Every spec runs as a sweep into
``DIR/<spec>/`` (resumable), then the map is made of the tables: per parameter, the grid points as
multiples of the model's value, and the held range, the widest run of grid points around the model's
value where every claim holds. ``DIR/robustness.csv`` has a row per grid point, ``DIR/robustness.md``
the map as a table, ``DIR/robustness.png`` the figure (docs/robustness.md).
"""
from __future__ import annotations

import argparse
import csv
import json
import pathlib
from dataclasses import dataclass

from base.config import load_scenario
from base.errors import ConfigError
from tools.sweep import load_spec, run_sweep

SPECS = pathlib.Path(__file__).resolve().parent.parent / "scenarios" / "sweeps" / "robustness"


@dataclass(frozen=True)
class Point:
    """One grid point: the parameter's multiple of the model's value, whether every claim held, the
    claims that failed and the worst claim's figure as a multiple of its limit."""

    factor: float
    held: bool
    failed: tuple[str, ...]
    worst: float


@dataclass(frozen=True)
class Row:
    """One parameter of the map: its truth key, the model's value and the grid points, by factor."""

    key: str
    model: float
    points: tuple[Point, ...]

    def held_range(self) -> tuple[float, float] | None:
        """The lowest and highest factors of the unbroken run of held points that holds the model (1.0)."""
        pts = sorted(self.points, key=lambda p: p.factor)
        at = [i for i, p in enumerate(pts) if abs(p.factor - 1.0) < 1e-9]
        if not at or not pts[at[0]].held:
            return None
        lo = hi = at[0]
        while lo > 0 and pts[lo - 1].held:
            lo -= 1
        while hi < len(pts) - 1 and pts[hi + 1].held:
            hi += 1
        return pts[lo].factor, pts[hi].factor

    def first_failures(self) -> tuple[Point | None, Point | None]:
        """The first failing grid point below and above the held range (None: none in the grid)."""
        rng = self.held_range()
        if rng is None:
            return None, None
        below = [p for p in self.points if p.factor < rng[0]]
        above = [p for p in self.points if p.factor > rng[1]]
        return (max(below, key=lambda p: p.factor) if below else None,
                min(above, key=lambda p: p.factor) if above else None)


def model_value(spec_path: pathlib.Path, key: str) -> float:
    """The plant's value of ``truth.<key>`` in the spec's base scenario without the sweep's change."""
    from sim_plant.params import TRUTH_SECTIONS, truths_for

    spec = load_spec(spec_path)
    section, _, name = key.rpartition(".")
    field = TRUTH_SECTIONS[section][name] if section else name
    return float(getattr(truths_for(load_scenario(spec.base_path))[0], field))


def read_row(spec_path: pathlib.Path, table: pathlib.Path, claims_file: pathlib.Path) -> Row:
    """The map's row of one finished sweep."""
    spec = load_spec(spec_path)
    (gkey, _), = spec.grid
    key = gkey.removeprefix("truth.")
    model = model_value(spec_path, key)
    limits = {k: v["limit"] for k, v in json.loads(claims_file.read_text()).items()}
    pts = []
    with table.open(newline="") as f:
        for r in csv.DictReader(f):
            loads = {k: float(r[k]) / lim for k, lim in limits.items()
                     if isinstance(lim, (int, float)) and lim > 0 and r.get(k, "") not in ("", "nan")}
            failed = tuple(k for k in limits if r.get(k, "") not in ("", "nan") and isinstance(limits[k], (int, float))
                           and _fails(float(r[k]), limits[k]))
            pts.append(Point(float(r[gkey]) / model, r["all_claims_hold"] == "True", failed,
                             max(loads.values(), default=float("nan"))))
    return Row(key, model, tuple(sorted(pts, key=lambda p: p.factor)))


def _fails(measured: float, limit: float) -> bool:
    """A figure past its (upper) limit: every claim of the first-order scenarios is an upper bound."""
    return measured > limit


def specs_in(folder: pathlib.Path) -> list[pathlib.Path]:
    """The robustness specs, one per parameter, in name order.

    Raises
    ------
    ConfigError
        When a spec does not sweep exactly one ``truth.`` key.
    """
    out = sorted(folder.glob("*.yaml"))
    if not out:
        raise ConfigError(str(folder), "(folder)", "sweep specs (*.yaml), one per parameter")
    for p in out:
        spec = load_spec(p)
        if len(spec.grid) != 1 or not spec.grid[0][0].startswith("truth."):
            raise ConfigError(str(p), "grid", "exactly one key, truth.<parameter>", [k for k, _ in spec.grid])
        if not any(abs(v - model_value(p, spec.grid[0][0].removeprefix("truth."))) < 1e-12
                   for v in spec.grid[0][1]):
            raise ConfigError(str(p), f"grid.{spec.grid[0][0]}", "a list of values that includes the model's own")
    return out


def _fmt(f: float) -> str:
    return f"{f:.3g}"


def _failure(p: Point | None) -> str:
    return "none in the grid" if p is None else f"{_fmt(p.factor)}: {', '.join(p.failed) or '?'}"


def write_map(rows: list[Row], out: pathlib.Path) -> pathlib.Path:
    """``robustness.csv`` (a row per grid point) and ``robustness.md`` (the map) in ``out``."""
    with (out / "robustness.csv").open("w", newline="") as f:
        w = csv.writer(f)
        w.writerow(["parameter", "model_value", "truth_factor", "truth_value", "all_claims_hold", "worst_claim_load",
                    "failed_claims"])
        for r in rows:
            for p in r.points:
                w.writerow([r.key, repr(r.model), repr(p.factor), repr(p.factor * r.model), p.held, repr(p.worst),
                            " ".join(p.failed)])
    lines = ["| parameter | model | grid (x model) | claims hold for truth in (x model) | first failure below | "
             "first failure above |", "|---|---|---|---|---|---|"]
    for r in rows:
        rng = r.held_range()
        lo, hi = r.first_failures()
        held = "none (not at the model)" if rng is None else f"{_fmt(rng[0])} .. {_fmt(rng[1])}"
        lines.append(f"| `{r.key}` | {r.model:g} | {', '.join(_fmt(p.factor) for p in r.points)} | {held} | "
                     f"{_failure(lo)} | {_failure(hi)} |")
    md = out / "robustness.md"
    md.write_text("\n".join(lines) + "\n")
    return md


def draw_map(rows: list[Row], path: pathlib.Path) -> pathlib.Path:
    """One panel per parameter: the worst claim's figure over its limit against the truth's factor."""
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    cols = 3
    nrow = (len(rows) + cols - 1) // cols
    fig, axes = plt.subplots(nrow, cols, figsize=(4.2 * cols, 2.9 * nrow), squeeze=False)
    for ax, r in zip(axes.flat, rows):
        x = [p.factor for p in r.points]
        y = [min(p.worst, 10.0) for p in r.points]
        rng = r.held_range()
        if rng is not None:
            ax.axvspan(rng[0], rng[1], color="tab:green", alpha=0.15, lw=0)
        ax.plot(x, y, "-", color="0.6", lw=1)
        ax.scatter(x, y, c=["tab:green" if p.held else "tab:red" for p in r.points], zorder=3, s=22)
        ax.axhline(1.0, color="k", lw=0.8, ls="--")
        ax.axvline(1.0, color="tab:blue", lw=0.8, ls=":")
        ax.set_yscale("log")
        ax.set_title(f"{r.key} (model {r.model:g})", fontsize=9)
        ax.set_xlabel("plant truth / model", fontsize=8)
        ax.set_ylabel("worst claim / its limit", fontsize=8)
        ax.tick_params(labelsize=7)
    for ax in list(axes.flat)[len(rows):]:
        ax.set_visible(False)
    fig.suptitle("first_order_undirected, 40 s: where the paper's claims hold (green) with the firmware on the "
                 "nominal car", fontsize=10)
    fig.tight_layout()
    fig.savefig(path, dpi=110)
    plt.close(fig)
    return path


def add_arguments(p: argparse.ArgumentParser) -> None:
    p.add_argument("--out", required=True, help="output directory: one sweep per parameter, robustness.{csv,md,png}")
    p.add_argument("--specs", default=str(SPECS), help="folder of sweep specs, one truth.<key> each")
    p.add_argument("--workers", type=int, default=None, help="local processes (default: this machine's cores)")
    p.add_argument("--no-figures", action="store_true", help="skip the figure")
    p.add_argument("--quiet", action="store_true", help="no progress bars")


def main(args: argparse.Namespace) -> int:
    if args.workers is not None and args.workers < 1:
        raise ConfigError("command line", "--workers", "a whole number >= 1", args.workers)
    out = pathlib.Path(args.out)
    rows = []
    for p in specs_in(pathlib.Path(args.specs)):
        d = out / p.stem
        table = run_sweep(load_spec(p), d, workers=args.workers, progress=not args.quiet)
        rows.append(read_row(p, table, d / "claims.json"))
    md = write_map(rows, out)
    if not args.no_figures:
        draw_map(rows, out / "robustness.png")
    print(md.read_text(), end="")
    print(f"dualbeacon robustness: {len(rows)} parameters, {sum(len(r.points) for r in rows)} runs; wrote {md}")
    return 0
