"""``dualbeacon networks --out DIR``: the paper's claims under network impairment, and how each law degrades.

1. The six paper scenarios at 5 % i.i.d. beacon loss and 20 ms latency, and the undirected ones also
   with the remote reaching one car at a time: ``DIR/claims.csv`` (a row per scenario and condition,
   every claim's figure) and ``DIR/claims.md``.
2. For each of the four laws (eq. 11-14), formation and speed error against beacon loss and against
   latency (with and without latency compensation): ``DIR/degradation.csv`` and
   ``DIR/degradation_{loss,latency}.png``, with the delay theory beside the measurement where it exists
   (:func:`delay_theory`).

Each point is one in-process ``sim`` run (noise on) of the whole scenario; runs go to this machine's cores.
"""
from __future__ import annotations

import argparse
import copy
import csv
import json
import math
import pathlib
from concurrent.futures import ProcessPoolExecutor
from typing import Any

import numpy as np
import yaml

from base.config import parse_scenario

PAPER = pathlib.Path(__file__).resolve().parent.parent / "scenarios" / "paper"
SCENARIOS = ("first_order_undirected", "first_order_directed", "second_order_undirected",
             "second_order_directed", "position_sync", "speed_sync")
#: One scenario per law for the degradation figures (the undirected graphs, where the paper claims formation).
LAWS = {"first_order": "first_order_undirected", "second_order": "second_order_undirected",
        "position_sync": "position_sync", "speed_sync": "speed_sync"}
LOSSES = (0.0, 0.2, 0.5, 0.8, 0.95)
LATENCIES_S = (0.0, 0.05, 0.2, 0.5, 0.9)
#: The remote's dwell ranges [s] for the one-car-at-a-time figure (ideal network).
DWELLS_S = ((0.2, 0.5), (0.5, 1.0), (2.0, 5.0), (10.0, 20.0))
CLAIM_NETWORK = {"beacon_loss": 0.05, "latency_s": 0.02}
LABELS = {"formation_error_m": "formation error [m]", "speed_error_m_s": "speed error [m/s]"}


def _doc(name: str) -> dict[str, Any]:
    return yaml.safe_load((PAPER / f"{name}.yaml").read_text())


def run_point(job: tuple[str, str, dict[str, Any], dict[str, Any] | None]) -> dict[str, Any]:
    """Run one scenario under one condition; return its row: the claims' figures and the summary errors."""
    from tools.claims import Series, evaluate
    from tools.simulate import run_simulation

    name, label, network, remote = job
    doc = copy.deepcopy(_doc(name))
    doc["network"] = network
    if remote is not None:
        doc["remote"] = remote
    sc = parse_scenario(doc, str(PAPER / f"{name}.yaml"))
    r = run_simulation(sc)
    claims = evaluate(sc, Series(r["t_s"], r["x_m"], r["v_m_s"], r["pitch_rad"], r["fallen"],
                                 r["saturated_fraction"]))
    judged = [c for c in claims if c.ok is not None]
    form = [c.measured for c in judged if "formation_error" in c.key or "position_error" in c.key]
    speed = [c.measured for c in judged if "speed_error" in c.key]
    row: dict[str, Any] = {"scenario": name, "condition": label, **{f"network.{k}": v for k, v in network.items()},
                           "remote": (remote or {}).get("mode", "all"),
                           "formation_error_m": max(form) if form else math.nan,
                           "speed_error_m_s": max(speed) if speed else math.nan,
                           "all_claims_hold": all(bool(c.ok) for c in judged),
                           "failed": " ".join(c.key for c in judged if not c.ok)}
    if "link_used" in r:
        row["delivered_share"] = float(np.mean(r["link_used"] / r["link_sent"]))
        row["beacon_age_mean_s"] = float(np.mean(r["link_age_mean_s"]))
        row["beacon_age_max_s"] = float(np.max(r["link_age_max_s"]))
    for c in judged:
        row[c.key] = c.measured
    return row


def claim_jobs() -> list[tuple[str, str, dict[str, Any], dict[str, Any] | None]]:
    """The claims table's runs: each paper scenario ideal and at 5 % / 20 ms; the undirected ones also with
    the remote on one car at a time."""
    jobs: list[tuple[str, str, dict[str, Any], dict[str, Any] | None]] = []
    for name in SCENARIOS:
        jobs += [(name, "ideal", {}, None), (name, "5% loss, 20 ms", dict(CLAIM_NETWORK), None)]
        if not _doc(name)["topology"].get("directed", False):
            jobs.append((name, "5% loss, 20 ms, remote one at a time", dict(CLAIM_NETWORK),
                         {"mode": "one_at_a_time", "dwell_s": [2.0, 5.0]}))
    return jobs


def degradation_jobs() -> list[tuple[str, str, dict[str, Any], dict[str, Any] | None]]:
    """The degradation figures' runs: per law, i.i.d. loss alone, and latency alone with and without
    compensation."""
    jobs: list[tuple[str, str, dict[str, Any], dict[str, Any] | None]] = []
    for law, name in LAWS.items():
        jobs += [(name, "loss", {"beacon_loss": p}, None) for p in LOSSES]
        jobs += [(name, "latency", {"latency_s": t}, None) for t in LATENCIES_S if t > 0]
        jobs += [(name, "latency, uncompensated", {"latency_s": t, "compensate_latency": False}, None)
                 for t in LATENCIES_S if t > 0]
        if law in ("first_order", "second_order"):
            jobs += [(name, f"remote one at a time, dwell {a:g}-{b:g} s", {}, {"mode": "one_at_a_time",
                                                                               "dwell_s": [a, b]})
                     for a, b in DWELLS_S]
    return jobs


def delay_theory(name: str) -> dict[str, float]:
    """The delay theory of a scenario's first-order consensus.

    For ``x' = -k L x(t - tau)`` (every state delayed, the textbook case) the consensus holds for
    ``tau < pi / (2 k lambda_max(L))``. Here a car's own state is current and only its neighbours' are
    late, with the reference pinning it (``k_bx > 0``): that system is stable for every delay, and a
    fleet moving at ``v`` sits ``k d v tau / k_bx`` behind the reference (d: a car's degree), the same
    for every car of a regular graph, so the formation itself is unbiased. Returns ``tau_margin_s``
    (the textbook bound), ``lambda_max`` and ``lag_per_s_m`` (the lag per second of delay at 1 m/s).
    """
    from base.topology import adjacency_matrix

    sc = parse_scenario(_doc(name), name)
    a = np.asarray(adjacency_matrix(sc.robot_ids, sc.topology.edges, sc.topology.directed), dtype=float)
    lap = np.diag(a.sum(axis=1)) - a
    lam = float(np.max(np.abs(np.linalg.eigvals(lap))))
    d = float(a.sum(axis=1).mean())
    k = sc.gains.k
    return {"lambda_max": lam, "tau_margin_s": math.pi / (2 * k * lam) if lam > 0 else math.inf,
            "lag_per_s_m": k * d / sc.gains.k_bx if sc.gains.k_bx > 0 else math.inf}


def _write(path: pathlib.Path, rows: list[dict[str, Any]]) -> None:
    keys: list[str] = []
    for r in rows:
        keys += [k for k in r if k not in keys]
    with path.open("w", newline="") as f:
        w = csv.DictWriter(f, keys)
        w.writeheader()
        w.writerows(rows)


def _markdown(rows: list[dict[str, Any]]) -> str:
    out = ["| scenario | condition | formation error [m] | speed error [m/s] | claims hold | failed |",
           "|---|---|---|---|---|---|"]
    for r in rows:
        out.append(f"| {r['scenario']} | {r['condition']} | {r['formation_error_m']:.4f} | "
                   f"{r['speed_error_m_s']:.4f} | {'yes' if r['all_claims_hold'] else 'no'} | {r['failed']} |")
    return "\n".join(out) + "\n"


def draw(rows: list[dict[str, Any]], out: pathlib.Path) -> list[pathlib.Path]:
    """The degradation figures, one column per law: formation error and speed error against loss and
    against latency, the claims' limits dashed, the textbook delay margin dotted (first order)."""
    import matplotlib
    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    paths = []
    for axis, key, unit in (("loss", "network.beacon_loss", "beacon loss [share]"),
                            ("latency", "network.latency_s", "latency [s]")):
        fig, axes = plt.subplots(2, len(LAWS), figsize=(4 * len(LAWS), 6.5), squeeze=False)
        for col, (law, name) in enumerate(LAWS.items()):
            ideal = [r for r in rows if r["scenario"] == name and r["condition"] == "loss"
                     and r.get("network.beacon_loss") == 0.0]
            for cond, style in ((axis, "o-"), (f"{axis}, uncompensated", "s--")):
                pts = [r for r in rows if r["scenario"] == name and r["condition"] == cond]
                if axis == "latency":
                    pts = [dict(r, **{key: 0.0}) for r in ideal] + pts if pts else pts
                if not pts:
                    continue
                xs = [float(r[key]) for r in pts]
                form_lim = {"position_sync": 0.01, "speed_sync": 0.02}.get(law, 0.05)
                for row_i, (metric, lim) in enumerate((("formation_error_m", form_lim),
                                                       ("speed_error_m_s", 0.02 if "sync" not in law else 0.01))):
                    ax = axes[row_i][col]
                    ax.plot(xs, [float(r[metric]) for r in pts], style, label=cond)
                    ax.axhline(lim, color="grey", ls=":", lw=1)
                    ax.set_yscale("log")
                    ax.set_xlabel(unit)
                    ax.set_ylabel(LABELS[metric])
            if axis == "latency" and law == "first_order":
                th = delay_theory(name)
                for ax in axes[:, col]:
                    ax.axvline(th["tau_margin_s"], color="red", ls=":", lw=1,
                               label=f"pi/(2 k lambda_max) = {th['tau_margin_s']:.2f} s")
            axes[0][col].set_title(f"{law} ({name})")
            axes[0][col].legend(fontsize=7)
        fig.tight_layout()
        p = out / f"degradation_{axis}.png"
        fig.savefig(p, dpi=90)
        plt.close(fig)
        paths.append(p)
    fig, axes = plt.subplots(1, 2, figsize=(9, 3.5))
    for law in ("first_order", "second_order"):
        pts = [r for r in rows if r["scenario"] == LAWS[law] and r["condition"].startswith("remote one at a time")]
        xs = [sum(d) / 2 for d in DWELLS_S][:len(pts)]
        for ax, metric in zip(axes, ("formation_error_m", "speed_error_m_s")):
            ax.plot(xs, [float(r[metric]) for r in pts], "o-", label=law)
            ax.set_xscale("log")
            ax.set_yscale("log")
            ax.set_xlabel("the remote's mean dwell on a car [s]")
            ax.set_ylabel(LABELS[metric])
    axes[0].axhline(0.05, color="grey", ls=":", lw=1)
    axes[1].axhline(0.02, color="grey", ls=":", lw=1)
    axes[0].legend(fontsize=8)
    axes[0].set_title("remote on one car at a time (ideal network)")
    fig.tight_layout()
    p = out / "degradation_remote.png"
    fig.savefig(p, dpi=90)
    plt.close(fig)
    return paths + [p]


def add_arguments(p: argparse.ArgumentParser) -> None:
    p.add_argument("--out", required=True, type=pathlib.Path, help="output directory")
    p.add_argument("--workers", type=int, default=None, help="processes (default: this machine's cores)")
    p.add_argument("--only", choices=("claims", "degradation"), default=None, help="run one part only")


def main(args: argparse.Namespace) -> int:
    out: pathlib.Path = args.out
    out.mkdir(parents=True, exist_ok=True)
    jobs = ([] if args.only == "degradation" else claim_jobs()) + ([] if args.only == "claims"
                                                                   else degradation_jobs())
    done = out / "rows.jsonl"     # a row a finished run: a killed run resumes where it stopped
    have = [json.loads(x) for x in done.read_text().splitlines()] if done.exists() else []
    keyed = {(r["scenario"], r["condition"], json.dumps(r["job_network"], sort_keys=True)): r for r in have}
    todo = [j for j in jobs if (j[0], j[1], json.dumps(j[2], sort_keys=True)) not in keyed]
    with ProcessPoolExecutor(args.workers) as pool, done.open("a") as f:
        for job, row in zip(todo, pool.map(run_point, todo)):
            row["job_network"] = job[2]
            keyed[(job[0], job[1], json.dumps(job[2], sort_keys=True))] = row
            f.write(json.dumps(row) + "\n")
            f.flush()
    rows = [keyed[(j[0], j[1], json.dumps(j[2], sort_keys=True))] for j in jobs]
    for r in rows:
        r.pop("job_network", None)
    claims = [r for r in rows if r["condition"] not in ("loss", "latency", "latency, uncompensated")
              and not r["condition"].startswith("remote one at a time, dwell")]
    deg = [r for r in rows if r not in claims]
    if claims:
        _write(out / "claims.csv", claims)
        (out / "claims.md").write_text(_markdown(claims))
        print(_markdown(claims))
    if deg:
        _write(out / "degradation.csv", deg)
        for p in draw(deg, out):
            print(p)
    return 0
