"""Sweep throughput: ``dualbeacon sweep`` of the 3-car 40 s first-order scenario against per-run ``sim``.

- ``sweep runs per minute``: a sweep of ``RUNS`` seeds of ``scenarios/paper/first_order_undirected.yaml``
  (noise on, no figures) on this machine's cores, start-up included, as runs per wall minute.
- baseline, same run: ``dualbeacon sim --no-figures --quiet`` of the same scenario, ``SIM_RUNS`` times
  one after another (a process, its imports, its MCAP log and its claims each time), as runs per minute.

The issue's targets: at least 20x the per-run baseline and at least 200 runs per minute. Set
``BENCH_SWEEP_RUNS`` / ``BENCH_SIM_RUNS`` for the issue's 200 / 10 (the rate hardly depends on them).
"""
from __future__ import annotations

import os
import pathlib
import subprocess
import sys
import tempfile
import time

import yaml

from tools.bench import Figure

ROOT = pathlib.Path(__file__).resolve().parent.parent
SCENARIO = ROOT / "scenarios" / "paper" / "first_order_undirected.yaml"
RUNS = int(os.environ.get("BENCH_SWEEP_RUNS", "40"))
SIM_RUNS = int(os.environ.get("BENCH_SIM_RUNS", "4"))
CLI = [sys.executable, "-m", "tools.cli"]


def run() -> list[Figure]:
    with tempfile.TemporaryDirectory() as tmp:
        d = pathlib.Path(tmp)
        spec = d / "spec.yaml"
        spec.write_text(yaml.safe_dump({"base": str(SCENARIO), "grid": {"seed": list(range(RUNS))}}))
        t0 = time.perf_counter()
        subprocess.run([*CLI, "sweep", str(spec), "--out", str(d / "sweep"), "--quiet", "--no-figures"], check=True,
                       stdout=subprocess.DEVNULL)
        sweep_rate = RUNS / (time.perf_counter() - t0) * 60.0
        t0 = time.perf_counter()
        for i in range(SIM_RUNS):
            subprocess.run([*CLI, "sim", str(SCENARIO), "--out", str(d / f"sim{i}"), "--seed", str(i), "--no-figures",
                            "--quiet"], check=True, stdout=subprocess.DEVNULL)
        sim_rate = SIM_RUNS / (time.perf_counter() - t0) * 60.0
    ratio = sweep_rate / sim_rate
    return [Figure(f"sweep runs per minute ({RUNS} runs, 3 cars 40 s, {os.cpu_count()} cores)", sweep_rate,
                   "runs/min", f"dualbeacon sim one after another ({SIM_RUNS} runs)", sim_rate,
                   ">= 200 runs/min and >= 20x", sweep_rate >= 200 and ratio >= 20)]


if __name__ == "__main__":
    from tools.bench import print_table

    print_table(run())
