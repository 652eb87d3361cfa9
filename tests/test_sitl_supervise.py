"""Issue 25: the real ``dualbeacon sitl`` command supervises its children and injects faults on purpose.

Each test runs the launcher once (``--spawn fork``: a restart is a fork, ~0.1 s, not a fresh interpreter),
on a scenario whose cars start in their formation slots (so a run of a few seconds is already formed up),
with the faults in the scenario's ``faults:`` list, and measures on the run's ``run.mcap`` (receive
times on one clock; the launcher's journal in its ``supervision`` metadata):

- B killed: A and C report DEGRADED within 3 beacon periods of B's last beacon (+ a telemetry period and
  a load margin) and keep |x_A - x_C + 2| <= 0.05 m while B is down; the launcher restarts B, which rejoins
  if its car is upright, else stays off (torque 0) and A and C keep it out of the consensus;
- C's firmware paused 200 ms: the driver's watchdog trips, C faults and stays off; A and B go on;
- the recorder killed: the cars are unaffected; the recorder restarts into a new part, and
  ``dualbeacon log recover`` and ``report`` read every part;
- lockstep, B killed: the plant fails within its lockstep timeout, the launcher ends without hanging
  and says why the run cannot resume.

Real time on this shared 2-core machine: a check that fails while the recording shows a stall that upsets
a car by design xfails naming the stall (tests/sitl_helpers.py); the firmware stopped on purpose is left out.
"""
from __future__ import annotations

import re
import time

import numpy as np
import pytest

from tests.sitl_helpers import bus_channel, cli, mcap_messages, write_scenario, xfail_if_the_machine_stalled
from tools.runparts import is_complete, supervision

pytestmark = [pytest.mark.netns, pytest.mark.timeout(240), pytest.mark.usefixtures("private_netns")]

BEACON_PERIOD_S = 1 / 50
TELEMETRY_PERIOD_S = 1 / 50
# Loaded 2-core machine: Zenoh delivery to the recorder and firmware cycles delayed by the scheduler.
LOAD_MARGIN_S = 0.080
DRIVER_FAULT = 8


def formed_up(tmp, name: str, duration_s: float, faults: list) -> object:
    """first_order_undirected with every car in its slot at t = 0 and a steady +0.3 m/s reference."""
    return write_scenario(tmp, "first_order_undirected", name, duration=duration_s, faults=faults,
                          robots=[{"id": "A", "offset": 0.0, "x0": 0.0}, {"id": "B", "offset": 4.0, "x0": 4.0},
                                  {"id": "C", "offset": 2.0, "x0": 2.0}],
                          reference={"x0": 0.0, "velocity": [[0.0, 0.3]]})


def sitl(scenario, out, *extra: str, timeout: float = 150):
    t0 = time.monotonic()
    r = cli("sitl", scenario, "--out", out, "--bus", bus_channel(), "--no-figures", "--spawn", "fork", *extra,
            timeout=timeout)
    print(f"sitl exited {r.returncode} after {time.monotonic() - t0:.1f} s\n{r.stderr[-2500:]}")
    assert "Traceback" not in r.stderr, r.stderr[-3000:]
    return r


def topics_by(mcap, topics: list[str]) -> dict[str, list[tuple[float, dict]]]:
    by: dict[str, list[tuple[float, dict]]] = {t: [] for t in topics}
    for tp, t, m in mcap_messages(mcap, topics):
        by[tp].append((t * 1e-9, m))
    return by


def steady(rows: list[tuple[float, dict]]) -> list[dict]:
    """The messages of a car's run past its start-up (0.5 s) and before its shutdown (the last 0.3 s)."""
    if not rows:
        return []
    t0, t1 = rows[0][0] + 0.5, rows[-1][0] - 0.3
    return [m for t, m in rows if t0 <= t <= t1]


def journal(mcap) -> list[dict]:
    events, _t0 = supervision(mcap)
    assert events, "no launcher journal in run.mcap"
    return events


def first(events: list[dict], kind: str, name: str) -> dict:
    found = [e for e in events if e["kind"] == kind and e["name"] == name]
    assert found, f"no {kind} event of {name}: {[(e['kind'], e['name']) for e in events]}"
    return found[0]


# ------------------------------------------------------------------------------------------- B killed
@pytest.fixture(scope="module")
def kill_b(tmp_path_factory):
    tmp = tmp_path_factory.mktemp("kill_b")
    sc = formed_up(tmp, "kill_b", 10.0, [[3.0, "kill", "firmware-B"]])
    r = sitl(sc, tmp / "run")
    return r, tmp / "run"


def test_kill_b_the_run_goes_on_and_b_is_restarted(kill_b):
    r, out = kill_b
    # B falls while dead (its driver's watchdog cuts the torque), so "no car falls" may fail: exit 0 or 1
    # (claims), never 3 (a child failed): the kill was asked for
    assert r.returncode in (0, 1), r.stderr[-3000:]
    assert "died without a fault asking for it" not in r.stderr
    ev = journal(out / "run.mcap")
    death, restart = first(ev, "death", "firmware-B"), first(ev, "restart", "firmware-B")
    assert death["asked"] and "SIGKILL" in death["text"]
    assert 3.0 <= death["t_s"] <= 3.3, death
    assert 0.4 <= restart["wall_s"] - death["wall_s"] <= 2.0, "the back-off is 0.5 s"
    assert not [e for e in ev if e["kind"] == "death" and e["name"] != "firmware-B"], ev
    rep = cli("report", out)
    assert "firmware-B killed by SIGKILL" in rep.stdout and "firmware-B restarted" in rep.stdout, rep.stdout
    assert ("B: rejoined at" in rep.stdout) or ("B: its restarted firmware was back" in rep.stdout), rep.stdout


def test_kill_b_neighbours_degrade_keep_their_gap_and_b_rejoins_or_stays_off(kill_b):
    _r, out = kill_b
    with xfail_if_the_machine_stalled(out / "run.mcap", skip_commands_of=(2,)):
        _check_kill_b(out)


def _check_kill_b(out) -> None:
    ev = journal(out / "run.mcap")
    t_kill, t_restart = first(ev, "death", "firmware-B")["wall_s"], first(ev, "restart", "firmware-B")["wall_s"]
    topics = [f"/robot/{r}/{k}" for r in "ABC" for k in ("beacon", "telemetry")] + \
        [f"/plant/{r}/state" for r in "ABC"] + ["/robot/B/motor_cmd"]
    by = topics_by(out / "run.mcap", topics)
    last_b = max(t for t, _ in by["/robot/B/beacon"] if t < t_restart)
    # the recorder (niced) stamps what it receives: on a loaded machine its receive lags the send
    assert t_kill - 0.5 <= last_b <= t_kill + 0.3, last_b - t_kill
    bound = 3 * BEACON_PERIOD_S + TELEMETRY_PERIOD_S + LOAD_MARGIN_S
    first_back = min((t for t, _ in by["/robot/B/beacon"] if t > t_restart), default=float("inf"))
    for r in "AC":
        tel = by[f"/robot/{r}/telemetry"]
        assert all(m["mode"] == "balancing" and not m["missing_neighbours"] for t, m in tel
                   if last_b - 1.0 <= t <= last_b), f"{r} was not balancing with all neighbours before the kill"
        deg = [(t, m) for t, m in tel if t > last_b and "B" in m["missing_neighbours"]]
        assert deg, f"{r} never reported B missing"
        assert deg[0][1]["mode"] == "degraded", deg[0][1]["mode"]
        print(f"{r} degraded {1e3 * (deg[0][0] - last_b):.0f} ms after B's last beacon (bound {1e3 * bound:.0f} ms)")
        assert deg[0][0] - last_b <= bound
        late = [m["mode"] for t, m in tel if last_b - 1.0 <= t <= max(u for u, _ in tel) - 0.2]
        assert set(late) <= {"balancing", "degraded"}, f"{r} left balancing: {sorted(set(late))}"
    # A and C keep their gap while B is down (plant truth paired by plant time)
    xa = {round(m["timestamp_s"], 4): m["x_m"] for t, m in by["/plant/A/state"] if t_kill <= t <= first_back}
    xc = {round(m["timestamp_s"], 4): m["x_m"] for t, m in by["/plant/C/state"] if t_kill <= t <= first_back}
    common = sorted(set(xa) & set(xc))
    assert len(common) >= 100, len(common)
    err = np.array([abs(xa[k] - xc[k] + 2.0) for k in common])
    print(f"|x_A - x_C + 2| while B is down: max {err.max():.4f} m over {common[-1] - common[0]:.2f} s")
    assert err.max() <= 0.05
    # B back: it rejoins when its car is upright, else stays off and A and C keep it out
    again = [m for t, m in by["/robot/B/beacon"] if t > t_restart]
    assert len(again) >= 50, f"{len(again)} beacons from the restarted B"
    t_end = max(t for t, _ in by["/robot/A/telemetry"])
    b_truth = [m for t, m in by["/plant/B/state"] if t > first_back + 1.0]
    fallen = bool(b_truth) and b_truth[0]["fallen"]
    for r in "AC":
        tail = [m for t, m in by[f"/robot/{r}/telemetry"] if t_end - 1.5 <= t <= t_end - 0.2]
        assert tail
        if fallen:
            assert all(m["missing_neighbours"] == ["B"] and m["mode"] == "degraded" for m in tail), tail[-1]
        else:
            assert all(m["missing_neighbours"] == [] for m in tail), tail[-1]
    if fallen:
        assert all(abs(m["torque_left_nm"]) < 1e-6 and abs(m["torque_right_nm"]) < 1e-6 for m in b_truth), \
            "torque on a fallen car"
        on = [m for t, m in by["/robot/B/motor_cmd"] if t > t_restart and m.get("enable")]
        assert not on, f"the restarted firmware armed a fallen car: {on[:2]}"
        assert again[-1]["mode"] in ("standby", "fault"), again[-1]["mode"]
    else:
        assert again[-1]["mode"] in ("balancing", "degraded"), again[-1]["mode"]
    print(f"B's car {'fell' if fallen else 'stayed upright'}; its last beacon says {again[-1]['mode']}")


# ------------------------------------------------------------------------------------------ C paused
def test_a_200_ms_pause_of_c_trips_its_watchdog_c_stays_off_a_and_b_go_on(tmp_path):
    sc = formed_up(tmp_path, "pause_c", 8.0, [[3.0, "pause", "firmware-C", 0.2]])
    r = sitl(sc, tmp_path / "run")
    out = tmp_path / "run"
    assert r.returncode in (0, 1), r.stderr[-3000:]
    ev = journal(out / "run.mcap")
    stop, cont = first(ev, "fault", "firmware-C"), first(ev, "resume", "firmware-C")
    # (the launcher's 10 ms poll sends the SIGCONT; on this loaded machine it may wake late)
    assert 0.19 <= cont["wall_s"] - stop["wall_s"] <= 0.5, cont["wall_s"] - stop["wall_s"]
    assert not [e for e in ev if e["kind"] == "death"], "a pause is not a death"
    with xfail_if_the_machine_stalled(out / "run.mcap", skip_commands_of=(3,)):
        plant_log = (out / "logs" / "plant.log").read_text()
        assert "'C': 1" in plant_log.split("watchdog trips")[-1].split(";")[0], plant_log[-600:]
        by = topics_by(out / "run.mcap", [f"/robot/{x}/telemetry" for x in "ABC"] + [f"/plant/{x}/state" for x in "ABC"])
        c = [(t, m) for t, m in by["/robot/C/telemetry"] if t > stop["wall_s"]]
        faults = [(t, m) for t, m in c if m["mode"] == "fault"]
        assert faults, "C never reported FAULT after its pause"
        t_fault = faults[0][0]
        assert int(faults[0][1]["fault_cause"]) & DRIVER_FAULT, faults[0][1]["fault_cause"]
        assert all(m["mode"] == "fault" for t, m in c if t >= t_fault), "C left FAULT"
        c_truth = [m for t, m in by["/plant/C/state"] if t > t_fault + 0.1]
        # the motor current decays exponentially once the driver cuts it
        assert c_truth and all(abs(m["torque_left_nm"]) < 1e-6 and abs(m["torque_right_nm"]) < 1e-6 for m in c_truth)
        for x in "AB":
            modes = {m["mode"] for m in steady(by[f"/robot/{x}/telemetry"])}
            assert modes <= {"balancing", "degraded"}, (x, modes)
            assert not any(m["fallen"] for _, m in by[f"/plant/{x}/state"]), f"{x} fell"
    rep = cli("report", out)
    assert "SIGSTOP to firmware-C" in rep.stdout and "firmware-C continued" in rep.stdout, rep.stdout


# ------------------------------------------------------------------------------------- recorder killed
def test_recorder_killed_restarts_into_a_new_part_and_the_cars_are_unaffected(tmp_path):
    sc = formed_up(tmp_path, "kill_recorder", 8.0, [[3.0, "kill", "recorder"]])
    out = tmp_path / "run"
    r = sitl(sc, out)
    ev = journal(out / "run.mcap")
    assert first(ev, "death", "recorder")["asked"]
    assert first(ev, "restart", "recorder")
    part1, part2 = out / "run.part1.mcap", out / "run.part2.mcap"
    assert part1.is_file() and not is_complete(part1), "the killed recorder's part should be cut off"
    assert is_complete(part2) and is_complete(out / "run.mcap")
    rec = cli("log", "recover", part1, "-o", tmp_path / "part1.fixed.mcap")
    assert rec.returncode == 0, rec.stderr
    assert is_complete(tmp_path / "part1.fixed.mcap")
    rep = cli("report", out)
    assert rep.returncode in (0, 1), rep.stderr
    assert "recorder killed by SIGKILL" in rep.stdout and "recorder restarted" in rep.stdout, rep.stdout
    # the stall excuse reads each part alone: the recorder's own gap between them is no pause of the cars
    with xfail_if_the_machine_stalled(tmp_path / "part1.fixed.mcap", part2):
        assert r.returncode == 0, r.stderr[-3000:]        # every claim holds, every child ended cleanly
        by = topics_by(out / "run.mcap", [f"/plant/{x}/state" for x in "ABC"] + [f"/robot/{x}/telemetry" for x in "ABC"])
        t = np.array([m["timestamp_s"] for _, m in by["/plant/A/state"]])
        assert t.min() < 1.0 and t.max() > 7.5, (t.min(), t.max())    # both parts: before and after the kill
        assert ((t > 1.0) & (t < 2.9)).any() and ((t > 4.5) & (t < 7.5)).any()
        for x in "ABC":
            modes = {m["mode"] for m in steady(by[f"/robot/{x}/telemetry"])}
            assert modes == {"balancing"}, (x, modes)
            assert not any(m["fallen"] for _, m in by[f"/plant/{x}/state"]), x


# ------------------------------------------------------------------------------------------ lockstep
def test_lockstep_a_killed_firmware_ends_the_run_within_the_timeout_and_says_why(tmp_path):
    sc = formed_up(tmp_path, "ls_kill_b", 6.0, [[1.0, "kill", "firmware-B"]])
    out = tmp_path / "run"
    t0 = time.monotonic()
    r = sitl(sc, out, "--lockstep", "--lockstep-timeout", "1", timeout=120)
    took = time.monotonic() - t0
    assert r.returncode in (0, 1), r.stderr[-3000:]          # the plant's timeout is the fault's consequence
    # (A and C may time out waiting for B's beacon first; then the plant misses all three)
    assert re.search(r"no motor command from car\(s\) [A-C, ]*B", r.stderr), r.stderr[-3000:]
    assert "cannot go on deterministically" in r.stderr, r.stderr[-3000:]
    ev = journal(out / "run.mcap")
    death = first(ev, "death", "firmware-B")
    assert abs(death["t_s"] - 1.0) <= 0.03, death["t_s"]       # on the simulated clock
    assert first(ev, "down", "firmware-B") and first(ev, "death", "plant")["asked"]
    assert first(ev, "end", "plant")
    msgs = mcap_messages(out / "run.mcap", ["/plant/A/state"])
    t_last = max(m["timestamp_s"] for _, _, m in msgs)
    assert 0.9 <= t_last <= 1.2, t_last
    rep = cli("report", out)
    assert "the run ended early" in rep.stdout, rep.stdout
    print(f"lockstep run with B killed at 1 s ended after {took:.1f} s")
