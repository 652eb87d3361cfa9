"""Where a run's simulated cars differ from the cars their firmwares were designed for."""
from __future__ import annotations

from dataclasses import fields

from base.car import CarModel
from base.config import Scenario
from sim_plant.params import truths_for


def model_vs_truth(sc: Scenario, rel_tol: float = 1e-12) -> list[tuple[str, str, float, float]]:
    """Each (robot, parameter, model value, truth value) where the plant's car is not the firmware's.

    Parameters
    ----------
    sc : base.config.Scenario
    rel_tol : float
        Relative difference below which two values count as equal [-].
    """
    rows = []
    for r, truth in zip(sc.robots, truths_for(sc)):
        for f in fields(CarModel):
            m, t = getattr(r.car, f.name), getattr(truth, f.name)
            if abs(t - m) > rel_tol * max(abs(m), abs(t)):
                rows.append((r.id, f.name, float(m), float(t)))
    return rows


def format_model_vs_truth(rows: list[tuple[str, str, float, float]]) -> list[str]:
    """The rows as aligned text lines, the relative difference last."""
    if not rows:
        return []
    w = max(len(name) for _, name, _, _ in rows)
    out = [f"  {'car':3}  {'parameter':{w}}  {'model':>11}  {'truth':>11}  {'truth/model':>11}"]
    for rid, name, m, t in rows:
        ratio = f"{(t / m - 1) * 100:+.2f} %" if m else "-"
        out.append(f"  {rid:3}  {name:{w}}  {m:11.5g}  {t:11.5g}  {ratio:>11}")
    return out
