"""``dualbeacon sim`` writes a readable MCAP, a summary and the figures; ``dualbeacon report`` judges it."""
from __future__ import annotations

import json
import pathlib
import subprocess
import sys

import pytest
from mcap.reader import make_reader

ROOT = pathlib.Path(__file__).resolve().parent.parent
DUALBEACON = pathlib.Path(sys.executable).with_name("dualbeacon")
SCEN = ROOT / "scenarios" / "paper" / "first_order_undirected.yaml"
PNG_MAGIC = b"\x89PNG\r\n\x1a\n"
FIGURES = ("positions", "position_differences", "speeds", "speed_differences", "pitch")


def _cli(*args, cwd=None):
    return subprocess.run([str(DUALBEACON), *map(str, args)], capture_output=True, text=True, timeout=300, cwd=cwd)


@pytest.fixture(scope="module")
def run_dir(tmp_path_factory):
    out = tmp_path_factory.mktemp("sim") / "tmp"
    r = _cli("sim", SCEN, "--out", out, "--duration", 5)
    assert r.returncode == 0, r.stderr
    assert "Traceback" not in r.stderr
    return out


def test_mcap_topics_schema_and_times(run_dir):
    with open(run_dir / "run.mcap", "rb") as f:
        reader = make_reader(f)
        summary = reader.get_summary()
        chans = {c.topic: c for c in summary.channels.values()}
        assert "/plant/A/state" in chans and "/robot/A/telemetry" in chans
        for rid in ("A", "B", "C"):
            assert f"/plant/{rid}/state" in chans and f"/robot/{rid}/telemetry" in chans
        ch = chans["/plant/A/state"]
        assert ch.message_encoding == "json"
        schema = summary.schemas[ch.schema_id]
        assert schema.encoding == "jsonschema"
        js = json.loads(schema.data)
        for k in ("x_m", "v_m_s", "pitch_rad", "pitch_rate_rad_s", "yaw_rad"):
            assert k in js["properties"], k
        counts = summary.statistics.channel_message_counts
        assert counts[ch.id] == 5 * 200              # ground truth every control step for 5 s
        assert counts[chans["/robot/A/telemetry"].id] > 0
        times, first = [], None
        for _s, c, m in reader.iter_messages(topics=["/plant/A/state"]):
            d = json.loads(m.data)
            first = first or d
            times.append(m.log_time)
            for k in ("x_m", "v_m_s", "pitch_rad", "pitch_rate_rad_s", "yaw_rad"):
                assert isinstance(d[k], float | int)
        # log time is simulated time, ns; the first message is the start state
        assert times[0] == 0 and times[-1] == pytest.approx(5e9 - 5e6, abs=1)
        assert all(b > a for a, b in zip(times, times[1:]))
        assert first["x_m"] == 0.0 and first["pitch_rad"] == 0.0
        tel = [json.loads(m.data) for _s, _c, m in reader.iter_messages(topics=["/robot/A/telemetry"])]
        for k in ("obs_x_m", "obs_v_m_s", "csi_eta1", "desired_x_m", "torque_left_nm", "mode"):
            assert k in tel[-1], k
        assert tel[-1]["mode"] == "BALANCING"


def test_summary_and_figures(run_dir):
    s = json.loads((run_dir / "summary.json").read_text())
    assert s["scenario"] == "first_order_undirected" and s["duration_s"] == 5.0 and s["cars"] == ["A", "B", "C"]
    assert isinstance(s["claims"], list) and s["claims"]
    assert s["all_claims_hold"] == all(c["ok"] is not False for c in s["claims"])
    for name in FIGURES:
        p = run_dir / f"{name}.png"
        data = p.read_bytes()
        assert data[:8] == PNG_MAGIC and len(data) > 5000, name
        import matplotlib.image
        img = matplotlib.image.imread(p)
        assert img.shape[0] > 100 and img.shape[1] > 100
        assert img.std() > 0.01    # not a blank image


def test_report_consistent_with_summary(run_dir):
    s = json.loads((run_dir / "summary.json").read_text())
    r = _cli("report", run_dir)
    assert r.returncode == (0 if s["all_claims_hold"] else 1), r.stdout + r.stderr
    assert "claim" in r.stdout and "the paper says" in r.stdout and "measured" in r.stdout
    for c in s["claims"]:
        assert c["key"] in r.stdout
    failed = sum(c["ok"] is False for c in s["claims"])
    assert ("all claims hold" in r.stdout) == (failed == 0)
    if failed:
        assert f"{failed} claim(s) do not hold" in r.stdout
    # the JSON form agrees with summary.json claim for claim
    rj = _cli("report", run_dir, "--json")
    assert rj.returncode == r.returncode
    claims = json.loads(rj.stdout)[str(run_dir)]
    assert [c["key"] for c in claims] == [c["key"] for c in s["claims"]]
    assert [c["ok"] for c in claims] == [c["ok"] for c in s["claims"]]
    # measured from the log, the figures are the live run's (the log holds the same ground truth)
    for a, b in zip(claims, s["claims"]):
        assert a["measured"] == pytest.approx(b["measured"], rel=1e-9, abs=1e-12), a["key"]


def test_report_missing_dir_one_clear_line(tmp_path):
    missing = tmp_path / "no_such_run"
    r = _cli("report", missing)
    assert r.returncode != 0
    lines = r.stderr.strip().splitlines()
    assert len(lines) == 1, r.stderr
    assert "no_such_run" in lines[0] and "Traceback" not in r.stderr


def test_report_saturation_share_matches_summary(tmp_path):
    import yaml
    doc = yaml.safe_load(SCEN.read_text())
    doc.update(duration=3.0, car={"motor": {"torque_max_nm": 0.03}},   # a weak motor: it saturates
               rates={"control_hz": 200, "plant_hz": 1000, "beacon_hz": 50, "telemetry_hz": 10})
    p = tmp_path / "weak.yaml"
    p.write_text(yaml.safe_dump(doc))
    out = tmp_path / "run"
    r = _cli("sim", p, "--out", out, "--quiet", "--no-figures")
    assert r.returncode == 0, r.stderr
    s = {c["key"]: c for c in json.loads((out / "summary.json").read_text())["claims"]}
    assert s["torque_saturated_share"]["measured"] > 0.0
    rj = _cli("report", out, "--json")
    rep = {c["key"]: c for c in json.loads(rj.stdout)[str(out)]}
    assert rep["torque_saturated_share"]["measured"] == pytest.approx(s["torque_saturated_share"]["measured"],
                                                                      rel=1e-9)
