"""PNG figures like the paper's: positions, position differences, speeds, speed differences, pitch.

Also ``overview.png``, all five on one page. Works on :class:`tools.claims.Series`, so
it draws from a live run or from any ``run.mcap``.
"""
from __future__ import annotations

import itertools
import pathlib

import matplotlib

matplotlib.use("Agg")
import matplotlib.pyplot as plt  # noqa: E402
import numpy as np  # noqa: E402

from tools.claims import Series  # noqa: E402
from base.config import Scenario  # noqa: E402

MAX_LINES = 12


def _pairs(sc: Scenario) -> list[tuple[int, int]]:
    ids = sc.robot_ids
    if len(ids) <= 4:
        return list(itertools.combinations(range(len(ids)), 2))
    pos = {r: i for i, r in enumerate(ids)}
    return [(pos[a], pos[b]) for a, b in sc.topology.edges][:MAX_LINES]


def _panels(sc: Scenario, s: Series) -> list[tuple[str, str, list[tuple[str, np.ndarray]], list[tuple[str, float]]]]:
    ids = sc.robot_ids
    cars = list(range(min(len(ids), MAX_LINES)))
    off = {r.id: r.offset_m for r in sc.robots}
    pairs = _pairs(sc)
    ref = [(f"{ids[i]}-{ids[j]} desired", off[ids[i]] - off[ids[j]]) for i, j in pairs]
    return [
        ("positions", "position x [m]", [(ids[i], s.x_m[:, i]) for i in cars], []),
        ("position_differences", "x_i - x_j [m]",
         [(f"{ids[i]}-{ids[j]}", s.x_m[:, i] - s.x_m[:, j]) for i, j in pairs], ref),
        ("speeds", "speed [m/s]", [(ids[i], s.v_m_s[:, i]) for i in cars], []),
        ("speed_differences", "v_i - v_j [m/s]",
         [(f"{ids[i]}-{ids[j]}", s.v_m_s[:, i] - s.v_m_s[:, j]) for i, j in pairs], [("zero", 0.0)]),
        ("pitch", "body pitch [rad]", [(ids[i], s.pitch_rad[:, i]) for i in cars],
         [("limit +0.35", 0.35), ("limit -0.35", -0.35)]),
    ]


def _draw(ax: plt.Axes, title: str, ylabel: str, lines: list[tuple[str, np.ndarray]], refs: list[tuple[str, float]],
          t: np.ndarray) -> None:
    for label, y in lines:
        ax.plot(t, y, label=label, linewidth=1.2)
    for label, y in refs:
        ax.axhline(y, color="0.5", linestyle="--", linewidth=0.8)
    ax.set_title(title.replace("_", " "))
    ax.set_xlabel("time [s]")
    ax.set_ylabel(ylabel)
    ax.grid(True, alpha=0.3)
    if lines:
        ax.legend(fontsize=7, loc="best")


def draw_figures(sc: Scenario, s: Series, out_dir: str | pathlib.Path) -> list[pathlib.Path]:
    """Write the five figures and ``overview.png`` into ``out_dir``; return their paths."""
    out = pathlib.Path(out_dir)
    out.mkdir(parents=True, exist_ok=True)
    paths = []
    panels = _panels(sc, s)
    for name, ylabel, lines, refs in panels:
        fig, ax = plt.subplots(figsize=(7, 3.6), dpi=110)
        _draw(ax, f"{sc.name}: {name}", ylabel, lines, refs, s.t_s)
        fig.tight_layout()
        p = out / f"{name}.png"
        fig.savefig(p)
        plt.close(fig)
        paths.append(p)
    fig, axes = plt.subplots(2, 3, figsize=(15, 7.5), dpi=100)
    for ax, (name, ylabel, lines, refs) in zip(axes.flat, panels):
        _draw(ax, name, ylabel, lines, refs, s.t_s)
    ax = axes.flat[5]
    ax.axis("off")
    ax.text(0.0, 0.95, f"{sc.name}\nobserver: {sc.observer}\n"
            f"graph: {'directed' if sc.topology.directed else 'undirected'} "
            f"{[list(e) for e in sc.topology.edges]}\nreference to: {list(sc.topology.reference_to)}\n"
            f"cars: {len(sc.robots)}, seed {sc.seed}, {sc.duration_s:g} s",
            va="top", family="monospace", fontsize=9)
    fig.tight_layout()
    p = out / "overview.png"
    fig.savefig(p)
    plt.close(fig)
    paths.append(p)
    return paths
