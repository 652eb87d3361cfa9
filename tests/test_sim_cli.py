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


def test_report_says_what_happened_faults_and_falls(tmp_path):
    """A fault limit of 1 mrad: a car that tilts past it faults on its pitch and, with no torque, falls.
    The report lists each such car's first FAULT with its cause and the time it fell, after the claims."""
    import yaml
    doc = yaml.safe_load(SCEN.read_text())
    doc.update(duration=3.0, limits={"fault_pitch_rad": 0.001})
    p = tmp_path / "touchy.yaml"
    p.write_text(yaml.safe_dump(doc))
    out = tmp_path / "run"
    assert _cli("sim", p, "--out", out, "--quiet", "--no-figures").returncode == 0
    r = _cli("report", out)
    assert r.returncode == 1 and "what happened:" in r.stdout, r.stdout
    text = r.stdout.split("what happened:")[1]
    faulted = [rid for rid in ("A", "B", "C") if f"{rid}: FAULT (PITCH_LIMIT) at t = " in text]
    assert faulted and all(f"{rid}: fell at t = " in text for rid in faulted), text
    assert "paused" not in text  # a sim run has no wall clock to pause
    rj = json.loads(_cli("report", out, "--json").stdout)
    assert len(rj["incidents"][str(out)]) == 2 * len(faulted)
    fallen = next(c for c in rj[str(out)] if c["key"] == "fallen_cars")
    assert fallen["measured"] == len(faulted)  # the claims table agrees with the incidents


def test_report_names_a_pause_of_the_plant_in_real_time():
    """``what_happened`` on a real-time run whose IMU frames stopped for 35 ms once and 20 ms once: both
    are counted, the longest is named with the firmwares whose commands stopped with it (then the
    machine stalled, and they get no line of their own), and a lockstep run says nothing of pauses."""
    import dataclasses

    import numpy as np

    from tools.claims import Series
    from tools.report import what_happened
    from tools.runlog import RunData
    from base.config import load_scenario

    sc = load_scenario(str(SCEN))
    rx = np.concatenate([np.arange(0, 1.0, 0.005), 1.03 + np.arange(0, 1.0, 0.005), 2.05 + np.arange(0, 1.0, 0.005)])
    t = np.arange(3) * 1.0
    z = np.zeros((3, 3))
    steady = 1.7e9 + np.arange(0.0025, 3.0, 0.005)
    stalled = steady[(steady < 1.7e9 + 1.0) | (steady > 1.7e9 + 1.03)]   # B stalled with the plant
    data = RunData(sc, Series(t, z, z, z, np.zeros(3, bool), np.zeros(3)), {}, "realtime", {}, 1.7e9 + rx,
                   {"A": steady, "B": stalled, "C": steady})
    lines = what_happened(data)
    assert len(lines) == 1 and "paused 2 time(s) for more than 15 ms" in lines[0], lines
    assert "the longest, 35 ms, ended 1.03 s into the run, and firmware B paused with it" in lines[0], lines
    alone = what_happened(dataclasses.replace(data, cmd_rx_s={"A": steady}))
    assert "no firmware's commands paused with it" in alone[0], alone
    assert what_happened(dataclasses.replace(data, mode="lockstep")) == []
    # the plant steady: B's pause is then its own (the next test)
    own = what_happened(dataclasses.replace(data, imu_rx_s=1.7e9 + np.arange(0, 3.0, 0.005)))
    assert len(own) == 2 and own[0].startswith("firmware B's motor commands paused 1 time(s)"), own


def test_report_names_a_pause_of_one_firmware_while_the_plant_ran_on():
    """``what_happened`` on a real-time run where the plant's IMU frames never paused, but car C's commands
    stopped for 60 ms (past the driver's 50 ms watchdog) and car A's for 30 ms: one line each, the longest
    pause with its end, whether it tripped the watchdog, and one line on why. A pause with the plant's
    (the machine stalled) is left to the plant's line, as the test above shows."""
    import numpy as np

    from tools.claims import Series
    from tools.report import what_happened
    from tools.runlog import RunData
    from base.config import load_scenario

    sc = load_scenario(str(SCEN))
    t0 = 1.7e9
    imu = t0 + np.arange(0, 3.0, 0.005)
    steady = t0 + np.arange(0.0025, 3.0, 0.005)
    c = steady[(steady < t0 + 2.0) | (steady > t0 + 2.06)]
    a = steady[(steady < t0 + 0.5) | (steady > t0 + 0.53)]
    z = np.zeros((3, 3))
    data = RunData(sc, Series(np.arange(3.0), z, z, z, np.zeros(3, bool), np.zeros(3)), {}, "realtime", {}, imu,
                   {"A": a, "B": steady, "C": c})
    lines = what_happened(data)
    assert len(lines) == 3, lines
    assert lines[0].startswith("firmware A's motor commands paused 1 time(s) for more than 15 ms while the plant "
                               "ran on; the longest, 3"), lines
    assert "within the motor driver's watchdog" in lines[0], lines
    assert lines[1].startswith("firmware C's motor commands paused 1 time(s)"), lines
    assert "the longest, 6" in lines[1] and "ended 2.06 s into the run" in lines[1], lines
    assert "longer than the motor driver's watchdog: it cut the torque" in lines[1], lines
    assert "50 ms watchdog" in lines[2] and "--lockstep" in lines[2], lines
    assert what_happened(RunData(sc, data.series, {}, "realtime", {}, imu, {"A": steady, "C": steady})) == []


def test_the_command_asks_openblas_for_one_thread_unless_told_otherwise() -> None:
    """``tools.cli`` (the ``dualbeacon`` command) sets ``OPENBLAS_NUM_THREADS=1`` before numpy loads, so
    no BLAS thread spin-waits beside the control loop; a value the user set is kept."""
    import os
    import subprocess
    import sys

    code = ("import os, tools.cli, numpy; numpy.ones((8, 8)) @ numpy.ones((8, 8)); "
            "print(os.environ['OPENBLAS_NUM_THREADS'], len(os.listdir('/proc/self/task')))")
    env = {k: v for k, v in os.environ.items() if k != "OPENBLAS_NUM_THREADS"}
    out = subprocess.run([sys.executable, "-c", code], capture_output=True, text=True, timeout=60, check=True, env=env,
                         cwd=ROOT)
    assert out.stdout.split() == ["1", "1"], out.stdout          # the variable, and no OpenBLAS thread
    out = subprocess.run([sys.executable, "-c", code], capture_output=True, text=True, timeout=60, check=True,
                         env={**env, "OPENBLAS_NUM_THREADS": "2"}, cwd=ROOT)
    assert out.stdout.split()[0] == "2", out.stdout
