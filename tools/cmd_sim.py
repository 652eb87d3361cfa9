"""``dualbeacon sim SCENARIO.yaml --out DIR``: run a scenario in-process on a simulated clock.

Writes ``DIR/run.mcap`` (ground truth, telemetry, 3D scene, events), ``DIR/summary.json``
(the paper's claims, measured) and the paper's figures as PNG files in ``DIR``.
"""
from __future__ import annotations

import argparse
import json
import pathlib
import sys
import time

import numpy as np
from tqdm import tqdm

from firmware_py.core import CoreOutputs
from sim_plant.plant import Plant
from tools.claims import Series, evaluate
from tools.mcaplog import McapLog
from tools.runlog import RunLogWriter
from base.config import Scenario, load_scenario
from sim_plant.params import truths_for
from tools.simulate import run_simulation


def add_arguments(p: argparse.ArgumentParser) -> None:
    p.add_argument("scenario", help="scenario YAML file (see docs/scenarios.md)")
    p.add_argument("--out", required=True, help="output directory (created)")
    p.add_argument("--duration", type=float, default=None, help="override the scenario's duration [s]")
    p.add_argument("--seed", type=int, default=None, help="override the scenario's seed")
    p.add_argument("--no-figures", action="store_true", help="skip the PNG figures")
    p.add_argument("--quiet", action="store_true", help="no progress bar, no claim table")


class SimTelemetry:
    """The ``on_step`` hook: ground truth every step, telemetry at the telemetry rate."""

    def __init__(self, writer: RunLogWriter, sc: Scenario) -> None:
        self.w = writer
        self.ids = sc.robot_ids
        self.div = int(round(sc.rates.control_hz / sc.rates.telemetry_hz))
        self.last = int(round(sc.duration_s * sc.rates.control_hz)) - 1
        self.steps = 0
        self.sat = np.zeros(len(self.ids), dtype=np.int64)

    def __call__(self, k: int, t_s: float, plant: Plant, out: CoreOutputs) -> None:
        self.steps += 1
        self.sat += out.saturated
        self.w.plant(t_s, plant.truth())
        if k % self.div and k != self.last:   # the last step too, so the final counters are logged
            return
        for i, rid in enumerate(self.ids):
            self.w.telemetry(t_s, rid, {
                "mode": int(out.mode[i]), "fault_cause": int(out.cause[i]),
                "obs_x_m": float(out.obs_x_m[i]), "obs_v_m_s": float(out.obs_v_m_s[i]),
                "desired_x_m": float(out.desired[i, 0]), "desired_v_m_s": float(out.desired[i, 1]),
                "desired_pitch_rad": float(out.desired[i, 2]), "desired_pitch_rate_rad_s": float(out.desired[i, 3]),
                "csi_eta1": float(out.csi_eta[i, 0]), "csi_eta2": float(out.csi_eta[i, 1]),
                "est_x_m": float(out.est_x_m[i]), "est_v_m_s": float(out.est_v_m_s[i]),
                "est_pitch_rad": float(out.est_pitch_rad[i]),
                "torque_left_nm": float(out.torque_left_nm[i]), "torque_right_nm": float(out.torque_right_nm[i]),
                "saturated": bool(out.saturated[i]), "saturated_steps": int(self.sat[i]), "steps": self.steps,
                "degraded": False, "missing_neighbours": []})


def run_to_dir(sc: Scenario, out: pathlib.Path, *, figures: bool = True, quiet: bool = False) -> dict[str, object]:
    """Run ``sc`` and write run.mcap, summary.json and the figures into ``out``; return the summary."""
    out.mkdir(parents=True, exist_ok=True)
    t0 = time.perf_counter()
    bar = None if quiet else tqdm(total=100, delay=1.0, unit="%", desc=sc.name, file=sys.stderr,
                                  bar_format="{desc}: {percentage:3.0f}%|{bar}| {elapsed}<{remaining}")
    last = [0]

    def progress(frac: float) -> None:
        if bar is not None:
            pct = int(frac * 100)
            bar.update(pct - last[0])
            last[0] = pct

    with McapLog(out / "run.mcap") as log:
        writer = RunLogWriter(log, sc)
        res = run_simulation(sc, on_step=SimTelemetry(writer, sc), progress=progress)
    if bar is not None:
        bar.close()
    wall = time.perf_counter() - t0
    series = Series(res["t_s"], res["x_m"], res["v_m_s"], res["pitch_rad"], res["fallen"], res["saturated_fraction"])
    summary = write_summary(sc, series, out, wall, figures)
    if "link_used" in res:   # network conditions: what each link delivered, beside its configuration
        from tools.handover import network_summary

        summary["network"] = network_summary(sc, res)
        (out / "summary.json").write_text(json.dumps(summary, indent=2))
    return summary


def summarise_log(out: pathlib.Path, wall_s: float, figures: bool = True) -> dict[str, object]:
    """summary.json and figures for a run directory whose ``run.mcap`` was written by the SITL recorder."""
    from tools.runlog import read_run

    data = read_run(out / "run.mcap")
    return write_summary(data.scenario, data.series, out, wall_s, figures)


def write_summary(sc: Scenario, series: Series, out: pathlib.Path, wall: float, figures: bool) -> dict[str, object]:
    """Evaluate the claims on a run and write ``summary.json`` (and the figures) into ``out``."""
    claims = evaluate(sc, series)
    res = {"x_m": series.x_m, "v_m_s": series.v_m_s, "pitch_rad": series.pitch_rad, "fallen": series.fallen,
           "saturated_fraction": series.saturated_fraction}
    summary = {"scenario": sc.name, "source": sc.source, "duration_s": sc.duration_s, "seed": sc.seed,
               "cars": sc.robot_ids, "wall_time_s": wall, "real_time_factor": sc.duration_s / wall,
               "final": {rid: {"x_m": float(res["x_m"][-1, i]), "v_m_s": float(res["v_m_s"][-1, i])}
                         for i, rid in enumerate(sc.robot_ids)},
               "max_abs_pitch_rad": float(np.abs(res["pitch_rad"]).max()),
               "fallen": [rid for i, rid in enumerate(sc.robot_ids) if res["fallen"][i]],
               "saturated_fraction": {rid: float(res["saturated_fraction"][i]) for i, rid in enumerate(sc.robot_ids)},
               "claims": [c.as_dict() for c in claims],
               "all_claims_hold": all(c.ok is not False for c in claims)}
    (out / "summary.json").write_text(json.dumps(summary, indent=2))
    if figures:
        from tools.figures import draw_figures

        draw_figures(sc, series, out)
    return summary


def main(args: argparse.Namespace) -> int:
    sc = load_scenario(args.scenario).with_overrides(args.duration, args.seed)
    truths_for(sc)  # the plant's truth: block is checked before anything is written
    out = pathlib.Path(args.out)
    summary = run_to_dir(sc, out, figures=not args.no_figures, quiet=args.quiet)
    if not args.quiet:
        from tools.report import print_claims
        from tools.claims import Claim

        print_claims(f"== {sc.name}: {summary['real_time_factor']:.1f}x real time, wrote {out}/run.mcap, "
                     "summary.json, figures", [Claim(**c) for c in summary["claims"]])  # type: ignore[arg-type]
    return 0
