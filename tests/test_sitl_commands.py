"""Fleet commands in a real ``dualbeacon sitl`` (real time, signed, the remote's script and a fault):

- the remote KILLs A at 3 s: A's commanded torque on the CAN log is zero within two control periods of
  the command's arrival (the recorder's receive time of the command, on the same machine and mesh);
- the remote ARMs A at 4 s, lying on the ground: refused, ``not_upright``, in A's log and telemetry;
- the remote is killed (-9) at 6 s: B and C hear no heartbeat for ``limits.remote_timeout_s`` and each
  makes a controlled STOP (HOLD): at rest (|v| < 0.05 m/s in the plant's truth) and upright afterwards.
"""
from __future__ import annotations

import numpy as np
import pytest

from firmware_py.prearm import REASONS
from tests.sitl_helpers import bus_channel, cli, mcap_messages, write_scenario

pytestmark = [pytest.mark.netns, pytest.mark.timeout(300), pytest.mark.usefixtures("private_netns")]

PERIOD_S = 1 / 200
KILL_AT_S, ARM_AT_S, REMOTE_DIES_S, TIMEOUT_S = 3.0, 4.0, 6.0, 0.5
# the STOP settles in 4 s in sim from 0.5 m/s (tests/test_fleet_commands_sim.py); 0.3 m/s here
SETTLE_S = 4.0


def test_kill_refused_arm_and_the_dead_man_in_a_real_sitl(tmp_path) -> None:
    duration = REMOTE_DIES_S + TIMEOUT_S + SETTLE_S + 1.5
    sc = write_scenario(
        tmp_path, "first_order_undirected", "sitlcmd", duration=duration,
        robots=[{"id": "A", "offset": 0.0, "x0": 0.0}, {"id": "B", "offset": 4.0, "x0": 4.0},
                {"id": "C", "offset": 2.0, "x0": 2.0}],
        reference={"x0": 0.0, "velocity": [[0.0, 0.3]]},
        limits={"remote_timeout_s": TIMEOUT_S},
        remote={"commands": [[KILL_AT_S, "kill", "A"], [ARM_AT_S, "arm", "A"]]},
        faults=[[REMOTE_DIES_S, "kill", "remote"]])
    out = tmp_path / "out"
    r = cli("sitl", sc, "--out", out, "--bus", bus_channel(), "--no-figures", "--spawn", "fork", timeout=240)
    assert "Traceback" not in r.stderr, r.stderr[-3000:]
    mcap = out / "run.mcap"
    assert mcap.exists(), r.stderr[-2000:]
    msgs = mcap_messages(mcap, ["/events", "/robot/A/motor_cmd", "/robot/A/telemetry", "/robot/B/telemetry",
                                "/robot/C/telemetry", "/plant/B/state", "/plant/C/state"])
    by: dict[str, list] = {}
    for tp, t, m in msgs:
        by.setdefault(tp, []).append((t * 1e-9, m))

    # KILL: the command's arrival, then A's motor commands on the CAN log
    kill = [t for t, m in by["/events"] if "command KILL to A" in m.get("message", "")]
    assert kill, "the recorder saw no KILL"
    t_kill = kill[0]
    after = [(t, m) for t, m in by["/robot/A/motor_cmd"] if t >= t_kill]
    nonzero = 0
    for t, m in after:
        if m["torque_left_nm"] == 0.0 and m["torque_right_nm"] == 0.0:
            break
        nonzero += 1
    print(f"motor commands of A with torque after the KILL arrived: {nonzero}")
    assert nonzero <= 2, f"{nonzero} commands with torque after the KILL (two control periods allow 2)"
    assert all(m["torque_left_nm"] == 0.0 and m["torque_right_nm"] == 0.0 for t, m in after[nonzero:]), \
        "torque came back before a re-arm"

    # the refused ARM: in A's log and its telemetry
    log_a = (out / "logs" / "firmware-A.log").read_text()
    assert "ARM refused" in log_a and "not_upright" in log_a, log_a[-1500:]
    codes = [m.get("arm_refused_code", 0.0) for t, m in by["/robot/A/telemetry"]]
    assert 1 + REASONS.index("not_upright") in codes
    assert by["/robot/A/telemetry"][-1][1]["mode"] == "killed"

    # the dead-man: B and C hold once the remote has been silent for the timeout, at rest and upright
    for car in ("B", "C"):
        tele = by[f"/robot/{car}/telemetry"]
        held = [t for t, m in tele if m["mode"] == "hold"]
        assert held, f"{car} never held"
        log = (out / "logs" / f"firmware-{car}.log").read_text()
        assert "the remote is silent" in log, log[-1500:]
        state = by[f"/plant/{car}/state"]
        moving = [abs(m["v_m_s"]) for t, m in state if held[0] - 1.0 < t < held[0]]
        assert moving and max(moving) > 0.2, f"{car} was not moving before the stop"
        rest = [(abs(m["v_m_s"]), abs(m["pitch_rad"])) for t, m in state if t > held[0] + SETTLE_S]
        assert rest, f"no truth of {car} {SETTLE_S} s after its stop"
        v, pitch = np.array(rest).T
        assert v.max() < 0.05 and pitch.max() < 0.2, (car, v.max(), pitch.max())
        assert not any(m.get("fallen") for t, m in state)


def test_scripted_commands_in_lockstep_apply_at_the_step_sim_applies_them(tmp_path) -> None:
    """Lockstep: the remote sends the commands ahead, stamped in simulated time; each car applies them at
    round(t_s * control_hz), as ``sim`` does, so the two runs' modes agree step by step."""
    from base.config import load_scenario
    from firmware_py.safety import Mode
    from tools.simulate import run_simulation

    stop_s, arm_s = 1.5, 2.5
    sc = write_scenario(tmp_path, "first_order_undirected", "lockcmd", duration=3.5,
                        remote={"commands": [[stop_s, "stop", "B"], [arm_s, "arm", "all"], [3.0, "kill", "C"]]})
    out = tmp_path / "out"
    r = cli("sitl", sc, "--out", out, "--bus", bus_channel(), "--no-figures", "--lockstep", timeout=240)
    assert "Traceback" not in r.stderr and (out / "run.mcap").exists(), r.stderr[-3000:]   # claims fail: C is killed
    sim = run_simulation(load_scenario(sc))
    for i, car in enumerate(("A", "B", "C")):
        tele = [m for _, _, m in mcap_messages(out / "run.mcap", [f"/robot/{car}/telemetry"])]
        steps = np.array([int(m["steps"]) for m in tele])
        codes = np.array([int(m["mode_code"]) for m in tele])
        # telemetry of step k carries the mode after step k - 1 ... k: compare with sim's mode of that step
        want = sim["mode"][steps - 1, i]
        assert np.array_equal(codes, want), (car, [(s, c, w) for s, c, w in zip(steps, codes, want) if c != w][:5])
    assert Mode.HOLD in sim["mode"][:, 1] and sim["mode"][-1, 2] == Mode.KILLED
