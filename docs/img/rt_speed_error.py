"""Make docs/img/rt_speed_error.png: real-time SITL speed error before and after the overrun fix.

Usage: ``.venv/bin/python docs/img/rt_speed_error.py BEFORE_RUN_DIR AFTER_RUN_DIR`` (two
``dualbeacon sitl scenarios/paper/first_order_undirected.yaml --out DIR`` runs; BEFORE made at
commit 2bc3bd6, AFTER at f2d01bc or later). Skipped cycles (a MotorCommand gap of 9 ms or more on
the recorder's receive times) are marked.
"""
from __future__ import annotations

import json
import sys

import matplotlib

matplotlib.use("Agg")
import matplotlib.pyplot as plt  # noqa: E402
import numpy as np  # noqa: E402
from mcap.reader import make_reader  # noqa: E402

from tools.runlog import read_run  # noqa: E402


def skips(run_dir: str, car: str) -> list[float]:
    """Plant-time seconds of the skipped cycles of one car."""
    with open(f"{run_dir}/run.mcap", "rb") as f:
        r = make_reader(f)
        t_state = t_cmd = None
        cmd = []
        for _, ch, m in r.iter_messages(topics=[f"/robot/{car}/motor_cmd", f"/plant/{car}/state"]):
            if ch.topic.endswith("state") and t_state is None:
                t_state = m.log_time * 1e-9 - json.loads(m.data)["timestamp_s"]
            elif ch.topic.endswith("motor_cmd"):
                cmd.append(m.log_time * 1e-9)
    c = np.array(cmd)
    gaps = np.diff(c)
    return [float(c[i] - t_state) for i in np.where(gaps >= 0.009)[0]]


def main() -> None:
    fig, axes = plt.subplots(2, 1, figsize=(11, 6), sharex=True, sharey=True)
    for ax, run_dir, title in zip(axes, sys.argv[1:3], ("before: a skipped cycle stepped as one period",
                                                         "after: it steps the time it took")):
        s = read_run(run_dir).series
        vr = np.where(s.t_s < 20.0, 0.5, -0.5)
        for j, car in enumerate("ABC"):
            ax.plot(s.t_s, 1e3 * (s.v_m_s[:, j] - vr), lw=0.7, label=f"car {car}")
            for t in skips(run_dir, car):
                ax.axvline(t, color=f"C{j}", lw=0.5, ls=":", alpha=0.7)
        ax.axhspan(-20, 20, color="0.9", zorder=0, label="claim: |v - v_r| <= 20 mm/s")
        ax.set_ylim(-80, 80)
        ax.set_xlim(8, 40)
        ax.set_ylabel("v - v_r [mm/s]")
        ax.set_title(f"real-time SITL, first_order_undirected: {title} (dotted: skipped cycles)", fontsize=10)
    axes[0].legend(loc="lower left", ncol=4, fontsize=8)
    axes[1].set_xlabel("plant time [s] (the reference reverses at 20 s)")
    fig.tight_layout()
    fig.savefig("docs/img/rt_speed_error.png", dpi=110)


if __name__ == "__main__":
    main()
