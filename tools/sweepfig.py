"""Figures of a sweep: each claim's figure against each numeric grid key, runs that failed marked."""
from __future__ import annotations

import csv
import json
import pathlib

import matplotlib

matplotlib.use("Agg")
import matplotlib.pyplot as plt  # noqa: E402

RESERVED = ("run", "all_claims_hold")


def _num(s: str) -> float | None:
    try:
        return float(s)
    except ValueError:
        return None


def draw_sweep(table: pathlib.Path, keys: list[str], out: pathlib.Path) -> list[pathlib.Path]:
    """One PNG per numeric grid key: every claim's figure (a panel each) against that key's value.

    Returns
    -------
    list of pathlib.Path
        The files written.
    """
    with table.open(newline="") as f:
        rows = list(csv.DictReader(f))
    if not rows:
        return []
    claims = [c for c in rows[0] if c not in RESERVED and c not in keys]
    meta_path = table.with_name("claims.json")
    meta = json.loads(meta_path.read_text()) if meta_path.exists() else {}
    out.mkdir(parents=True, exist_ok=True)
    paths = []
    for key in keys:
        xs = [_num(r[key]) for r in rows]
        if any(x is None for x in xs) or len(set(xs)) < 2:
            continue
        fig, axes = plt.subplots(len(claims), 1, figsize=(7, 1.9 * len(claims) + 0.6), sharex=True, squeeze=False)
        for ax, c in zip(axes[:, 0], claims):
            ys = [_num(r[c]) for r in rows]
            ok = [r["all_claims_hold"] == "True" for r in rows]
            ax.scatter([x for x, o in zip(xs, ok) if o], [y for y, o in zip(ys, ok) if o], s=14, c="tab:blue",
                       label="all claims hold")
            ax.scatter([x for x, o in zip(xs, ok) if not o], [y for y, o in zip(ys, ok) if not o], s=18,
                       c="tab:red", marker="x", label="a claim fails")
            limit, unit = meta.get(c, {}).get("limit"), meta.get(c, {}).get("unit", "")
            if limit is not None:
                ax.axhline(limit, color="tab:red", lw=0.8, ls="--", label="the claim's limit")
            ax.set_ylabel(f"{c.replace('_', ' ')}\n[{unit}]", fontsize=7)
            ax.grid(alpha=0.3)
        axes[0, 0].legend(fontsize=7, loc="best")
        axes[-1, 0].set_xlabel(key)
        fig.suptitle(f"{table.parent.name}: claims against {key}", fontsize=9)
        fig.tight_layout()
        p = out / f"sweep_{key.replace('.', '_')}.png"
        fig.savefig(p, dpi=110)
        plt.close(fig)
        paths.append(p)
    return paths
