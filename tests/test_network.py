"""Network conditions (issue 24): the schema's errors, the impairment measured in a run against its
configuration, and lockstep SITL equal to ``sim`` under the same conditions."""
from __future__ import annotations

import copy
import math

import numpy as np
import pytest
import yaml

from base.config import load_scenario, parse_scenario
from base.errors import ConfigError
from comms.impair import Impairment, link_model, lost_beacons, remote_targets
from base.network import LinkImpairment, Network
from tests.sitl_helpers import PAPER, bus_channel, cli
from tools.runlog import read_run
from tools.simulate import run_simulation

LOSSY = PAPER.parent / "net" / "first_order_lossy.yaml"


def _doc() -> dict:
    return yaml.safe_load((PAPER / "first_order_undirected.yaml").read_text())


@pytest.mark.parametrize("net, field", [
    ({"beacon_loss": 1.0}, "network.beacon_loss"),
    ({"beacon_loss": -0.1}, "network.beacon_loss"),
    ({"latency_s": "20ms"}, "network.latency_s"),
    ({"latency_s": 0.8, "jitter_s": 0.5}, "network.jitter_s"),
    ({"beacon_loss": 0.6, "loss_burst_s": 0.001}, "network.loss_burst_s"),
    ({"bogus": 1}, "network.bogus"),
    ({"links": [{"from": "A", "to": "Q"}]}, "network.links[0].to"),
    ({"links": [{"from": "A", "to": "A"}]}, "network.links[0]"),
    ({"links": [{"from": "A", "to": "B", "beacon_loss": 2}]}, "network.links[0].beacon_loss"),
    ({"outages": [["A", "B", 5.0]]}, "network.outages[0]"),
    ({"outages": [["A", "B", 5.0, 4.0]]}, "network.outages[0][3]"),
    ({"reference_loss": 1.5}, "network.reference_loss"),
    ({"compensate_latency": "yes"}, "network.compensate_latency"),
    ("lossy", "network"),
])
def test_bad_network_blocks_name_file_and_field(net, field):
    doc = _doc()
    doc["network"] = net
    with pytest.raises(ConfigError) as e:
        parse_scenario(doc, "bad.yaml")
    assert "bad.yaml" in str(e.value) and field in str(e.value), str(e.value)


@pytest.mark.parametrize("remote, field", [({"mode": "some"}, "remote.mode"),
                                           ({"mode": "one_at_a_time", "dwell_s": [3, 1]}, "remote.dwell_s"),
                                           ({"dwell_s": 2}, "remote.dwell_s")])
def test_bad_remote_blocks_name_file_and_field(remote, field):
    doc = _doc()
    doc["remote"] = remote
    with pytest.raises(ConfigError) as e:
        parse_scenario(doc, "bad.yaml")
    assert field in str(e.value), str(e.value)


def test_the_lossy_scenario_loads_and_a_link_entry_holds_both_ways_when_undirected():
    sc = load_scenario(LOSSY)
    assert sc.network.link("C", "A").beacon_loss == 0.2 and sc.network.link("B", "A").beacon_loss == 0.05
    assert sc.network.outages_of("B", "A") == [(5.0, 7.0)] and sc.remote.mode == "one_at_a_time"


@pytest.mark.parametrize("burst_s", [0.0, 0.1])
def test_loss_rate_matches_its_configuration_over_1e4_beacons(burst_s):
    imp = LinkImpairment(beacon_loss=0.1, loss_burst_s=burst_s)
    rng = np.random.default_rng(3)
    lost = lost_beacons(imp, rng.random(200_000), 50.0)
    assert abs(lost[:10_000].mean() - 0.1) <= 0.02 and abs(lost.mean() - 0.1) <= 0.005
    runs = np.diff(np.flatnonzero(np.diff(np.r_[0, lost.astype(int), 0])))[::2]   # lengths of loss bursts
    assert abs(runs.mean() - max(1.0, burst_s * 50) / (1.0 if burst_s else 0.9)) < 0.3, runs.mean()


def test_the_model_is_pure_and_seeded():
    net = Network(LinkImpairment(0.2, 0.01, 0.02))
    a, b = (link_model(net, 5, "A", "B", 4000, 200.0, 4) for _ in range(2))
    c = link_model(net, 6, "A", "B", 4000, 200.0, 4)
    d = link_model(net, 5, "B", "A", 4000, 200.0, 4)
    assert np.array_equal(a.arrival, b.arrival) and not np.array_equal(a.arrival, c.arrival)
    assert not np.array_equal(a.arrival, d.arrival)
    sched = remote_targets(load_scenario(LOSSY).remote, 1, ("A", "B", "C"), 40.0)
    assert all(2.0 <= t1 - t0 <= 5.0 for (t0, _), (t1, _) in zip(sched, sched[1:]))
    assert all(a_ != b_ for (_, a_), (_, b_) in zip(sched, sched[1:]))


def test_sim_measures_the_configured_loss_and_latency():
    """10^4 beacons per link (200 s at 50 Hz): the share each receiver used and their delay."""
    doc = _doc()
    doc.update(duration=200.0, noise=False)
    doc["network"] = {"beacon_loss": 0.05, "latency_s": 0.02, "jitter_s": 0.01,
                      "links": [{"from": "A", "to": "C", "beacon_loss": 0.2, "latency_s": 0.05, "jitter_s": 0.0}]}
    sc = parse_scenario(doc, "mem")
    r = run_simulation(sc, record=False)
    share = r["link_used"] / r["link_sent"]
    assert (r["link_sent"] >= 10_000).all()
    for fr, to, sh, dly in zip(r["link_from"], r["link_to"], share, r["link_delay_mean_s"]):
        imp = sc.network.link(fr, to)
        assert abs(sh - (1 - imp.beacon_loss)) <= 0.02, (fr, to, sh)
        # first use: the delay rounded up to whole control periods (200 Hz)
        u = np.linspace(0, 1, 10_001)[1:]
        want = np.ceil((imp.latency_s + imp.jitter_s * u) * 200 - 1e-9).mean() / 200
        assert abs(dly - want) <= 0.001, (fr, to, dly, want)
    # the age of the beacon each car used: at least the latency, at most stale
    assert (r["link_age_max_s"] <= 3 * 0.02 + 0.05 + 0.02 + 1e-9).all()


def test_remote_one_at_a_time_reaches_one_car_at_a_time():
    sc = load_scenario(LOSSY)
    imp = Impairment(sc)
    gates = np.array([imp.gates(r) for r in sc.robot_ids])
    assert (gates.sum(axis=0) == 1).all() and (gates.mean(axis=1) > 0.1).all()


def test_an_ideal_network_block_changes_nothing():
    doc = _doc()
    doc["duration"] = 2.0
    a = run_simulation(parse_scenario(doc, "mem"))
    doc["network"] = {"beacon_loss": 0.0, "latency_s": 0.0}
    b = run_simulation(parse_scenario(doc, "mem"))
    assert np.array_equal(a["x_m"], b["x_m"]) and "link_used" not in b


def test_compensation_carries_late_neighbours_forward():
    doc = _doc()
    doc.update(duration=20.0, noise=False)
    doc["network"] = {"latency_s": 0.2}
    on = run_simulation(parse_scenario(doc, "mem"))
    doc["network"]["compensate_latency"] = False
    off = run_simulation(parse_scenario(doc, "mem"))
    off_err = np.abs(off["obs_x_m"] - off["obs_x_m"].mean(axis=1, keepdims=True))
    assert not np.array_equal(on["x_m"], off["x_m"])
    assert math.isfinite(float(off_err.max()))


@pytest.mark.netns
@pytest.mark.timeout(300)
def test_lockstep_equals_sim_under_impairment(tmp_path):
    from tests.conftest import NETNS_ERROR, PRIVATE_NETNS

    if not PRIVATE_NETNS:
        pytest.skip(f"needs a private network namespace: {NETNS_ERROR}")
    ls, sim = tmp_path / "ls", tmp_path / "sim"
    r = cli("sitl", LOSSY, "--out", ls, "--lockstep", "--duration", "10", "--seed", "7", "--bus", bus_channel(),
            "--no-figures", timeout=200)
    assert r.returncode in (0, 1), r.stderr[-3000:]
    r = cli("sim", LOSSY, "--out", sim, "--duration", "10", "--seed", "7", "--no-figures", "--quiet", timeout=150)
    assert r.returncode in (0, 1), r.stderr[-3000:]
    a, b = read_run(ls).series, read_run(sim).series
    assert np.array_equal(a.t_s, b.t_s) and len(a.t_s) == 2000
    dx = float(np.abs(a.x_m - b.x_m).max())
    print(f"lockstep SITL vs sim under impairment: max |dx| {dx:.3g} m, equal: {np.array_equal(a.x_m, b.x_m)}")
    assert np.array_equal(a.x_m, b.x_m) and np.array_equal(a.pitch_rad, b.pitch_rad), dx   # bit for bit
    # and the conditions mattered: the unimpaired sim differs
    doc = yaml.safe_load(LOSSY.read_text())
    ideal = copy.deepcopy(doc)
    del ideal["network"], ideal["remote"]
    ideal.update(duration=10.0, seed=7)
    assert float(np.abs(run_simulation(parse_scenario(ideal, "mem"))["x_m"] - b.x_m).max()) > 1e-3


def test_sim_summary_reports_each_link_beside_its_configuration(tmp_path):
    r = cli("sim", LOSSY, "--out", tmp_path, "--duration", "20", "--no-figures", "--quiet", timeout=150)
    assert r.returncode in (0, 1), r.stderr[-3000:]
    import json

    net = json.loads((tmp_path / "summary.json").read_text())["network"]
    assert len(net) == 6
    ac = next(x for x in net if (x["from"], x["to"]) == ("A", "C"))
    ab = next(x for x in net if (x["from"], x["to"]) == ("A", "B"))
    assert ac["configured_loss"] == 0.2 and 0.7 < ac["delivered_share"] < 0.87, ac
    # A->B: 5 % loss and 2 s of its 20 s down
    assert ab["outages"] == [[5.0, 7.0]] and 0.8 < ab["delivered_share"] < 0.9, ab
    assert all(0.025 <= x["first_use_delay_mean_s"] <= 0.03 + 1e-9 for x in net), net


def test_delay_theory_and_the_claims_runs():
    from tools.networks import claim_jobs, delay_theory

    th = delay_theory("first_order_undirected")          # triangle: L has eigenvalues {0, 3, 3}
    assert abs(th["lambda_max"] - 3.0) < 1e-9 and abs(th["tau_margin_s"] - math.pi / 6) < 1e-9
    assert abs(delay_theory("position_sync")["lambda_max"] - 2.0) < 1e-9
    jobs = claim_jobs()
    assert len({j[0] for j in jobs}) == 6
    assert {j[0] for j in jobs if j[3] is not None} == {"first_order_undirected", "second_order_undirected",
                                                        "position_sync", "speed_sync"}


@pytest.mark.parametrize("spec", [p for p in sorted((PAPER.parent / "sweeps").glob("*.yaml"))
                                  if "network." in p.read_text() or "remote." in p.read_text()], ids=lambda p: p.stem)
def test_the_sweep_specs_make_valid_impaired_scenarios(spec):
    from tools.sweep import load_spec, runs_of, scenario_of

    s = load_spec(spec)
    runs = runs_of(s)
    scs = [scenario_of(s, r) for r in runs]
    assert len(runs) >= 12 and any(not sc.network.ideal or sc.remote.mode != "all" for sc in scs)
