"""Issue 4 at process level: kill one car's firmware in a real-time 3-car SITL run, then restart it.

The fleet is the launcher's own command lines (:func:`tools.cmd_sitl.build_children`), started and watched
by the test (the launcher itself ends the run when a child dies). Scenario: first_order_undirected shortened
the reference reversal at t = 18 s; the test ends the run 3 s after B is back. B is killed once the formation has
converged; A and C still hear each other and the reference, so B is not needed for their formation.

What must hold (measured on the recorder's run.mcap, receive times on one clock):

- A and C report B missing (DEGRADED) within 3 beacon periods + one telemetry period + a load margin
  of B's last beacon;
- A and C keep their gap, |x_A - x_C + 2| <= 0.05 m, while B is dead;
- B restarted with the same command line rejoins: its beacons arrive again; A and C report all neighbours
  fresh if B balances, and keep B out (a FAULT neighbour leaves the consensus) if its car fell.

B's car is not held while its firmware is dead: its motor driver's watchdog cuts the torque and it falls
(a real car would). The restarted firmware must then not drive a fallen car: it ends in FAULT, torque off.
"""
from __future__ import annotations

import signal
import time

import numpy as np
import pytest

from hal.frames import ImuSample, MotorCommand
from tests.sitl_helpers import CanWatch, Fleet, bus_channel, mcap_messages, wait_for, write_scenario, xfail_if_the_machine_stalled

pytestmark = [pytest.mark.netns, pytest.mark.timeout(150)]

BEACON_PERIOD_S = 1 / 50
TELEMETRY_PERIOD_S = 1 / 50
# Loaded 2-core machine: Zenoh delivery to the recorder and firmware cycles delayed by the scheduler.
LOAD_MARGIN_S = 0.080
KILL_AT_S, RESTART_AT_S = 9.0, 13.0
DURATION_S = 60.0           # the plant's; the test stops the run 3 s after the restarted B is back on the bus
REJOIN_TIMEOUT_S = 40.0     # a Python process start (numba, zenoh, python-can) takes 5-15 s on this loaded machine


@pytest.fixture(scope="module")
def run(tmp_path_factory, private_netns_module):
    """One 25 s run: B killed at ~9 s, restarted at ~14 s. Returns the parsed log and the bus frames."""
    tmp = tmp_path_factory.mktemp("fleet")
    sc = write_scenario(tmp, "first_order_undirected", "fleet_kill", duration=DURATION_S,
                        reference={"x0": -1.5, "velocity": [[0.0, 0.5], [18.0, -0.5], [36.0, 0.5]]})
    bus = bus_channel()
    f = Fleet(sc, tmp / "run", bus)
    w = CanWatch(bus)
    try:
        f.start()
        assert wait_for(lambda: w.count(ImuSample, 1) > 0, 60), f"the plant never started\n{f.logs()}"
        t0 = time.monotonic()
        time.sleep(KILL_AT_S)
        f.check_running(["plant", "firmware-A", "firmware-B", "firmware-C", "recorder", "remote"])
        t_kill = time.time()
        f.signal("firmware-B", signal.SIGKILL)
        f.wait_exit("firmware-B", 5)
        time.sleep(max(0.0, RESTART_AT_S - (time.monotonic() - t0)))
        f.check_running(["plant", "firmware-A", "firmware-C", "recorder"])
        t_restart = time.time()
        f.restart("firmware-B")
        back = wait_for(lambda: any(t > t_restart for t, _ in w.of(MotorCommand, 2)), REJOIN_TIMEOUT_S, 0.1)
        assert back is not None, f"the restarted firmware B sent nothing within {REJOIN_TIMEOUT_S} s\n{f.logs()}"
        time.sleep(3.0)
        f.check_running(["plant", "firmware-A", "firmware-C", "firmware-B"])
        t_end = time.time()
        f.check_running(["recorder"])
        codes = f.stop()
        assert codes["firmware-A"] == 0 and codes["firmware-C"] == 0, (codes, f.logs())
    finally:
        w.close()
        f.kill_all()
    topics = [f"/robot/{r}/{k}" for r in "ABC" for k in ("beacon", "telemetry")] + [f"/plant/{r}/state" for r in "ABC"]
    by: dict[str, list[tuple[float, dict]]] = {}
    for tp, t, m in mcap_messages(f.out / "run.mcap", topics):
        by.setdefault(tp, []).append((t * 1e-9, m))
    return {"by": by, "t_kill": t_kill, "t_restart": t_restart, "t_end": t_end, "cmds_B": w.of(MotorCommand, 2),
            "mcap": f.out / "run.mcap"}


@pytest.fixture(scope="module")
def private_netns_module():
    from tests.conftest import NETNS_ERROR, PRIVATE_NETNS

    if not PRIVATE_NETNS:
        pytest.skip(f"needs a private network namespace: {NETNS_ERROR}")


def test_kill_degrades_neighbours_keeps_formation_and_rejoins(run):
    """In real time on a shared machine a stall can upset a car: then the checks xfail naming the stall
    (B's own commands, stopped on purpose, do not count), and fail otherwise."""
    with xfail_if_the_machine_stalled(run["mcap"], skip_commands_of=(2,)):
        _check_kill_degrade_rejoin(run)


def _check_kill_degrade_rejoin(run) -> None:
    by, t_kill, t_restart, t_end = run["by"], run["t_kill"], run["t_restart"], run["t_end"]
    # --- degraded within 3 beacon periods of B's last beacon
    b_beacons = [t for t, _ in by["/robot/B/beacon"]]
    last_b = max(t for t in b_beacons if t < t_restart)
    # (receive times: under load the recorder gets B's last beacons up to a few 100 ms late)
    assert t_kill - 0.1 <= last_b <= t_kill + 0.5, (last_b - t_kill)
    bound = 3 * BEACON_PERIOD_S + TELEMETRY_PERIOD_S + LOAD_MARGIN_S
    delays = {}
    for r in "AC":
        tel = by[f"/robot/{r}/telemetry"]
        before = [m for t, m in tel if last_b - 1.0 <= t <= last_b]
        assert before, f"no telemetry of {r} before the kill"
        bad = [(m["mode"], int(m["fault_cause"]), m["missing_neighbours"], int(m["overruns"])) for m in before
               if m["missing_neighbours"] or m["mode"] != "balancing"]
        assert not bad, (f"{r} was not balancing with all neighbours fresh before the kill (mode, fault cause, "
                         f"missing, overruns): {bad[:3]}")
        deg = [(t, m) for t, m in tel if t > last_b and "B" in m["missing_neighbours"]]
        assert deg, f"{r} never reported B missing"
        t_deg, m_deg = deg[0]
        assert m_deg["mode"] == "degraded" and m_deg["degraded"], m_deg["mode"]
        delays[r] = t_deg - last_b
        # and it stays degraded until the restart
        assert all("B" in m["missing_neighbours"] for t, m in tel if t_deg <= t < t_restart)
    print(f"degrade delay after B's last beacon: " + ", ".join(f"{r} {1e3 * d:.0f} ms" for r, d in delays.items())
          + f" (bound {1e3 * bound:.0f} ms)")
    for r, d in delays.items():
        assert d <= bound, f"{r} degraded {1e3 * d:.0f} ms after B's last beacon (bound {1e3 * bound:.0f} ms)"

    # --- A and C keep their formation while B is dead (plant truth, paired by plant time)
    xa = {round(m["timestamp_s"], 4): m["x_m"] for t, m in by["/plant/A/state"] if t_kill + 1.0 <= t <= t_restart}
    xc = {round(m["timestamp_s"], 4): m["x_m"] for t, m in by["/plant/C/state"] if t_kill + 1.0 <= t <= t_restart}
    common = sorted(set(xa) & set(xc))
    assert len(common) >= 200 * 2.5, len(common)     # ~3 s at the plant's 200 Hz
    err = np.array([abs(xa[k] - xc[k] + 2.0) for k in common])
    print(f"A-C formation error while B is dead: max {err.max():.4f} m over {common[-1] - common[0]:.1f} s")
    assert err.max() <= 0.05

    # --- B's car: torque cut by its driver's watchdog, it falls
    b_plant = by["/plant/B/state"]
    fell = [t for t, m in b_plant if m["fallen"]]
    print(f"car B fell {fell[0] - t_kill:.2f} s after its firmware was killed" if fell else "car B did not fall")

    # --- rejoin: B's beacons arrive again. A neighbour in STANDBY or FAULT leaves the consensus (490799f), so
    # A and C count B as fresh again only if the restarted B balances; on a fallen car it must be in FAULT
    # and they keep it out (missing, DEGRADED) although its beacons arrive.
    again = [(t, m) for t, m in by["/robot/B/beacon"] if t > t_restart]
    assert again, "no beacon from the restarted B"
    t_again = again[0][0]
    print(f"restarted B's first beacon {t_again - t_restart:.2f} s after the restart; "
          f"its last beacon mode {again[-1][1]['mode']}")
    assert len(again) >= 50 * 1.0, len(again)           # at least 1 s of beacons at 50 Hz
    b_ok = again[-1][1]["mode"] in ("balancing", "degraded")
    for r in "AC":
        tel = by[f"/robot/{r}/telemetry"]
        tail = [m for t, m in tel if t_end - 1.5 <= t <= t_end]
        assert tail
        if b_ok:
            assert all(m["missing_neighbours"] == [] for m in tail), \
                [m["missing_neighbours"] for m in tail if m["missing_neighbours"]][:3]
        else:
            assert all(m["missing_neighbours"] == ["B"] and m["mode"] == "degraded" for m in tail), \
                [(m["mode"], m["missing_neighbours"]) for m in tail][:3]
        print(f"{r} at the end: missing {tail[-1]['missing_neighbours']} (B's beacons say {again[-1][1]['mode']})")


def test_restarted_firmware_on_a_fallen_car_stays_off(run):
    """B's car fell while its firmware was dead; the restarted firmware (``--arm``) must not drive it."""
    by, t_restart = run["by"], run["t_restart"]
    b_plant = by["/plant/B/state"]
    fallen_at_restart = [m["fallen"] for t, m in b_plant if t <= t_restart][-1]
    if not fallen_at_restart:
        pytest.skip("car B did not fall while its firmware was dead")
    b_tel = [(t, m) for t, m in by["/robot/B/telemetry"] if t > t_restart]
    assert b_tel, "no telemetry from the restarted B"
    modes = [(round(t - t_restart, 2), int(m["mode_code"]), int(m["fault_cause"])) for t, m in b_tel]
    print(f"restarted B: first modes {modes[:3]}, last {modes[-1]}")
    # the first sensor set starts the pitch estimate at the accelerometer's tilt (~pi/2), so the arm
    # request is refused: the car stays in STANDBY (or FAULT), never BALANCING
    assert all(m != 1 for _, m, _ in modes), f"the restarted firmware armed a fallen car: {modes[:5]}"
    late = [m for t, m in b_plant if t > t_restart + 1.0]
    assert late and all(m["fallen"] and m["torque_left_nm"] == 0 and m["torque_right_nm"] == 0 for m in late)
    on = [(round(t - t_restart, 3), m) for t, m in run["cmds_B"] if t > t_restart and m.enable]
    print(f"restarted B sent {len(on)} enabled motor command(s) to its fallen car")
    assert not on, f"the restarted firmware armed a fallen car (pitch ~pi/2): {on[:3]}"
