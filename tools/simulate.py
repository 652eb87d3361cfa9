"""The in-process runner: the plant and every car's control core on one simulated clock.

Per control step k, at t_k = k / control_hz:

1. the plant's sensors are sampled and passed through the DBC's scaled integers;
2. each car's core steps on them, on its neighbours' last beacons (published at step
   k-1 or earlier) and on the reference;
3. the motor commands pass through the DBC too; the plant integrates to t_{k+1} with the commands
   of step k-1 (a command acts from the next period on, as the motor driver does in the SITL);
4. every ``control_hz / beacon_hz`` steps each car publishes a beacon (its observer state).

This is the same order the lockstep SITL follows, so the two agree.
"""
from __future__ import annotations

from dataclasses import dataclass, field
from typing import Callable, Mapping

import numpy as np

from comms.remote import ReferenceScript
from firmware_py import core
from firmware_py.observers import Neighbours, RefInput
from firmware_py.prearm import ArmState, calibrated, refusal
from firmware_py.safety import Mode
from hal import quantise
from sim_plant.params import truths_for
from tools.handover import Handover
from sim_plant.plant import Plant
from base.fleet import Calibration
from base.config import Scenario


@dataclass
class History:
    """Per-step records at control rate: ``t_s`` (T,), every other field (T, N)."""

    t_s: list[float] = field(default_factory=list)
    cols: dict[str, list[np.ndarray]] = field(default_factory=dict)

    def add(self, t_s: float, **arrays: np.ndarray) -> None:
        self.t_s.append(t_s)
        for k, v in arrays.items():
            self.cols.setdefault(k, []).append(np.asarray(v).copy())

    def arrays(self) -> dict[str, np.ndarray]:
        out = {k: np.array(v) for k, v in self.cols.items()}
        out["t_s"] = np.array(self.t_s)
        return out


def neighbour_index(scenario: Scenario) -> tuple[np.ndarray, np.ndarray]:
    """Padded neighbour lists: index (N, M) into the robot list and a mask (N, M) of real entries."""
    ids = scenario.robot_ids
    pos = {r: i for i, r in enumerate(ids)}
    hears = scenario.topology.hears(ids)
    m = max((len(h) for h in hears.values()), default=0)
    idx = np.zeros((len(ids), m), dtype=np.int64)
    mask = np.zeros((len(ids), m))
    for i, r in enumerate(ids):
        for j, nbr in enumerate(hears[r]):
            idx[i, j], mask[i, j] = pos[nbr], 1.0
    return idx, mask


def command_steps(sc: Scenario, steps: int) -> dict[int, list[tuple[str, str]]]:
    """The scenario's ``remote.commands`` by the control step they apply at (round(t_s * control_hz)).

    Returns
    -------
    dict of int to list of (str, str)
        Step -> [(command, target), ...] in script order; commands past the run are left out.
    """
    out: dict[int, list[tuple[str, str]]] = {}
    for c in sc.remote_commands:
        k = int(round(c.t_s * sc.rates.control_hz))
        if k < steps:
            out.setdefault(k, []).append((c.command, c.target))
    return out


def command_events(sc: Scenario, cmds: list[tuple[str, str]], state: core.CoreState, gyro_pitch: np.ndarray,
                   refused: list[tuple[int, str, str]], k: int) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    """(arm, stop, kill) (N,) bool for one step's commands; an ARM that fails a pre-arm check is refused
    (appended to ``refused`` as (step, robot, reason)), as the firmware refuses it."""
    n = len(sc.robots)
    arm, stop, kill = np.zeros(n, bool), np.zeros(n, bool), np.zeros(n, bool)
    for what, target in cmds:
        for i, r in enumerate(sc.robots):
            if target != "all" and target != r.id:
                continue
            if what == "arm":
                why = None if int(state.mode[i]) in (Mode.BALANCING, Mode.HOLD) else refusal(sc.limits, ArmState(float(state.pitch_rad[i]), float(gyro_pitch[i]),
                                                  float(state.v_m_s[i]), calibrated(r.car), 0.0))
                if why is None:
                    arm[i] = True
                else:
                    refused.append((k, r.id, why))
            elif what == "stop":
                stop[i] = True
            else:
                kill[i] = True
    return arm, stop, kill


StepHook = Callable[[int, float, Plant, core.CoreOutputs], None]


def run_simulation(scenario: Scenario, *, on_step: StepHook | None = None, record: bool = True,
                   progress: Callable[[float], None] | None = None,
                   calibrations: Mapping[str, Calibration] | None = None) -> dict[str, np.ndarray]:
    """Run a scenario in-process.

    Parameters
    ----------
    scenario : Scenario
    on_step : callable, optional
        ``on_step(k, t_s, plant, outputs)`` after each control step (logging).
    record : bool
        Keep a per-step history (turn off for very large fleets).
    progress : callable, optional
        Called with the fraction done, about 100 times per run.
    calibrations : mapping of str to base.fleet.Calibration, optional
        Each car's car-file calibration by robot id, for its estimator (``dualbeacon car calibrate-*``).

    Returns
    -------
    dict of ndarray
        The history (empty apart from ``t_s`` when ``record`` is False), plus ``fallen`` and
        ``saturated_fraction`` per car.
    """
    sc = scenario
    cars = truths_for(sc)
    n = len(sc.robots)
    x0 = np.array([r.x0_m for r in sc.robots])
    dt = 1.0 / sc.rates.control_hz
    steps = int(round(sc.duration_s * sc.rates.control_hz))
    beacon_div = int(round(sc.rates.control_hz / sc.rates.beacon_hz))
    cfg = core.make_fleet_config(sc, calibrations=calibrations)   # each car designed on the car its firmware knows
    state = core.init_state(x0)
    plant = Plant(cars, x0, sc.seed, sc.noise, sc.rates.plant_hz, sc.rates.control_hz)
    idx, mask = neighbour_index(sc)
    offsets = cfg.offsets_m
    nb_offsets = offsets[idx]
    hears_ref = np.array([r.id in sc.topology.reference_to for r in sc.robots], dtype=float)
    ref_x, ref_v = ReferenceScript(sc.reference.velocity, sc.reference.x0_m)(np.arange(steps) * dt)
    pub_x = state.obs_x_m.copy()
    pub_v = state.obs_v_m_s.copy()
    pub_on = np.ones(n)        # 1 while a car is balancing: cars in STANDBY or FAULT leave the consensus
    # -- network (tools/handover.py): beacons and the reference through the impairment model
    net = None if sc.network.ideal and sc.remote.mode == "all" else Handover(sc, idx, mask, pub_x, pub_v, steps)
    false = np.zeros(n, dtype=bool)
    arm = np.ones(n, dtype=bool)
    valid = np.ones(n, dtype=bool)
    sat_count = np.zeros(n)
    applied_l, applied_r = np.zeros(n), np.zeros(n)
    hist = History()
    scripted = command_steps(sc, steps)
    refused: list[tuple[int, str, str]] = []
    every = max(1, steps // 100)
    for k in range(steps):
        t = k * dt
        raw = plant.sample()
        gp, gy, ax, az = quantise.quantise_imu(raw.gyro_pitch_rad_s, raw.gyro_yaw_rad_s, raw.accel_x_m_s2,
                                               raw.accel_z_m_s2)
        enc = quantise.wrap_encoder_counts(raw.enc_counts)
        if net is None:
            nbrs, ref_w = Neighbours(pub_x[idx], pub_v[idx], nb_offsets, mask * pub_on[idx]), hears_ref
        else:
            nx, nv, nw = net.neighbours(k)
            nbrs, ref_w = Neighbours(nx, nv, nb_offsets, nw), net.reference_weight(hears_ref, k)
        c_arm, c_stop, c_kill = (command_events(sc, scripted[k], state, gp, refused, k) if k in scripted
                                 else (false, false, false))
        inp = core.CoreInputs(gp, gy, ax, az, enc, valid, nbrs,
                              RefInput(np.full(n, ref_x[k]), np.full(n, ref_v[k]), ref_w),
                              false, false, (arm if k == 0 else false) | c_arm, false, stop=c_stop, kill=c_kill)
        state, out = core.step(cfg, state, inp, dt)
        tl, tr = quantise.quantise_motor_command(out.torque_left_nm, out.torque_right_nm)
        sat_count += out.saturated
        if record:
            truth = plant.truth()
            hist.add(t, x_m=truth["x_m"], v_m_s=truth["v_m_s"], pitch_rad=truth["pitch_rad"],
                     yaw_rad=truth["yaw_rad"], obs_x_m=out.obs_x_m, obs_v_m_s=out.obs_v_m_s,
                     desired_x_m=out.desired[:, 0], desired_v_m_s=out.desired[:, 1],
                     desired_pitch_rad=out.desired[:, 2], torque_left_nm=tl, torque_right_nm=tr,
                     est_pitch_rad=out.est_pitch_rad, est_v_m_s=out.est_v_m_s, est_x_m=out.est_x_m, mode=out.mode)
        if on_step is not None:
            on_step(k, t, plant, out)
        plant.advance(applied_l, applied_r)   # the command of step k-1: a real loop's one-sample delay
        applied_l, applied_r = np.where(out.enable, tl, 0.0), np.where(out.enable, tr, 0.0)
        if (k + 1) % beacon_div == 0:
            pub_x, pub_v = out.obs_x_m.copy(), out.obs_v_m_s.copy()
            pub_on = (out.mode == core.Mode.BALANCING).astype(float)
            if net is not None:
                net.publish((k + 1) // beacon_div, pub_x, pub_v, pub_on)
        if progress is not None and (k % every == 0 or k == steps - 1):
            progress((k + 1) / steps)
    res = hist.arrays() if record else {"t_s": np.array([])}
    res["fallen"] = plant.fallen.copy()
    res["saturated_fraction"] = sat_count / max(steps, 1)
    if net is not None:
        res.update(net.stats(sc.robot_ids))
    # refused ARMs: (step, robot index, reason index into firmware_py.prearm.REASONS), (R, 3)
    from firmware_py.prearm import REASONS
    res["arm_refused"] = np.array([(k, sc.robot_ids.index(r), REASONS.index(w)) for k, r, w in refused],
                                  dtype=np.int64).reshape(-1, 3)
    return res
