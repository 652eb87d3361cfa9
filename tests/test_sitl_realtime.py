"""Whole-run SITL properties (issues 3, 4 and 5), with the real launcher ``dualbeacon sitl``.

(a) real-time SITL of the 3-car first-order scenarios, undirected and directed, their full 40 s, over
    Zenoh beacons, meets the paper's claims (``dualbeacon report DIR`` exits 0), checked on the run's
    ground truth too;
(b) the same run (40 s >= the 30 s the issue asks for) loses nothing: the recorder's ``loss_summary``
    has zero CAN counter gaps and zero beacon gaps;
(c) each firmware stops when the plant ends the run, not on a sensor-timeout FAULT;
(d) lockstep SITL twice with the same seed (once with exec'd processes, once with ``--spawn fork``)
    gives identical plant trajectories, and they match ``dualbeacon sim`` of the same scenario within
    1e-6 m over 10 s.
"""
from __future__ import annotations

import json

import numpy as np
import pytest

from tests.sitl_helpers import PAPER, bus_channel, cli, mcap_metadata, xfail_if_the_machine_stalled
from tools.claims import evaluate
from tools.runlog import read_run

pytestmark = [pytest.mark.netns, pytest.mark.timeout(240)]
SCEN = PAPER / "first_order_undirected.yaml"


@pytest.fixture(scope="module", params=["first_order_undirected", "first_order_directed"])
def rt_run(request, tmp_path_factory):
    from tests.conftest import NETNS_ERROR, PRIVATE_NETNS

    if not PRIVATE_NETNS:
        pytest.skip(f"needs a private network namespace: {NETNS_ERROR}")
    out = tmp_path_factory.mktemp("rt") / "run"
    r = cli("sitl", PAPER / f"{request.param}.yaml", "--out", out, "--bus", bus_channel(), "--no-figures",
            timeout=200)
    assert r.returncode in (0, 1), r.stderr[-3000:]   # 1: a claim failed (the claim tests say which, and why)
    return out


@pytest.mark.slow
def test_realtime_meets_paper_claims(rt_run):
    """Every claim, the speeds' 0.02 m/s included. (Before the firmware stepped skipped cycles' time and
    told the estimator a stale set's age, each overrun kicked a car's speed by ~0.05 m/s.)

    On a machine shared with other work, real time can stall long enough to fault or upset a car; the
    check then xfails naming the stall (:func:`xfail_if_the_machine_stalled`), and fails otherwise."""
    r = cli("report", rt_run, timeout=120)
    print(r.stdout[-2500:])
    with xfail_if_the_machine_stalled(rt_run / "run.mcap"):
        assert r.returncode == 0, r.stdout[-2500:]


@pytest.mark.slow
def test_realtime_formation_pitch_and_falls_hold(rt_run):
    """The claims the reference timing does not touch: formation (claimed for the undirected graph only),
    pitch, falls, saturation."""
    run = read_run(rt_run)
    assert run.series.t_s[-1] >= 39.9
    claims = {c.key: c for c in evaluate(run.scenario, run.series)}
    formation = ("formation_error_before_t=20_s", "formation_error_last_1_s") if not run.scenario.topology.directed \
        else ()
    with xfail_if_the_machine_stalled(rt_run / "run.mcap"):
        for key in (*formation, "max_pitch", "fallen_cars", "torque_saturated_share"):
            c = claims[key]
            print(f"{key}: {c.measured:.4g} (limit {c.limit})")
            assert c.ok, c


@pytest.mark.slow
def test_realtime_run_loses_nothing(rt_run):
    s = mcap_metadata(rt_run / "run.mcap", "loss_summary")
    assert s is not None, "no loss_summary metadata"
    d = {k: json.loads(v) for k, v in s.items()}
    print({k: v for k, v in d.items() if k.endswith("_total") or k == "mcap_dropped"})
    assert d["can_frames_total"] > 3 * 40 * 200 * 3 * 0.9          # IMU + encoders + command per car and step
    assert d["zenoh_received_total"] > 3 * 40 * 50
    assert d["beacon_gaps_total"] == 0
    assert d["can_counter_gaps_total"] == 0, {n: v["counter_gaps"] for n, v in d["can_per_node"].items()}
    # the ground truth the claims are computed from: one PlantTruth a control step, none missing
    assert d["plant_gaps_total"] == 0 and d["zenoh_per_sender"]["plant"]["received"] >= 40 * 200 * 0.99


@pytest.mark.slow
def test_realtime_firmware_ends_with_the_plant(rt_run):
    """The plant ends a real-time run; each firmware notices (no sensors past the duration) and stops
    there, before its sensor timeout, instead of running out its grace period and faulting on it."""
    for rid in "ABC":
        last = (rt_run / "logs" / f"firmware-{rid}.log").read_text().strip().splitlines()[-1]
        assert "the plant ended the run" in last, last  # (a FAULT mid-run, on a loaded machine, still ends so)


@pytest.fixture(scope="module")
def lockstep_runs(tmp_path_factory):
    from tests.conftest import NETNS_ERROR, PRIVATE_NETNS

    if not PRIVATE_NETNS:
        pytest.skip(f"needs a private network namespace: {NETNS_ERROR}")
    base = tmp_path_factory.mktemp("ls")
    outs = []
    for i in range(2):
        out = base / f"sitl{i}"
        # the second run forks its processes from the launcher (--spawn fork): the same trajectories
        r = cli("sitl", SCEN, "--out", out, "--lockstep", "--duration", "10", "--seed", "7", "--bus", bus_channel(),
                "--no-figures", *(["--spawn", "fork"] if i else []), timeout=150)
        assert r.returncode == 0, r.stderr[-3000:]
        outs.append(out)
    sim = base / "sim"
    r = cli("sim", SCEN, "--out", sim, "--duration", "10", "--seed", "7", "--no-figures", "--quiet", timeout=150)
    assert r.returncode == 0, r.stderr[-3000:]
    return [read_run(o).series for o in outs], read_run(sim).series


def test_lockstep_is_repeatable_and_matches_sim(lockstep_runs):
    (a, b), sim = lockstep_runs
    assert a.t_s[-1] >= 9.99 and len(a.t_s) == 2000, (a.t_s[-1], len(a.t_s))
    assert np.array_equal(a.t_s, b.t_s)
    assert np.array_equal(a.x_m, b.x_m) and np.array_equal(a.pitch_rad, b.pitch_rad), \
        float(np.abs(a.x_m - b.x_m).max())
    assert np.array_equal(a.t_s, sim.t_s), (len(a.t_s), len(sim.t_s))
    dx = float(np.abs(a.x_m - sim.x_m).max())
    print(f"lockstep SITL vs sim: max |dx| {dx:.3g} m over {a.t_s[-1]:.2f} s")
    assert dx <= 1e-6
    assert float(np.abs(a.x_m[-1] - a.x_m[0]).max()) > 1.0     # the cars did move
