"""``dualbeacon firmware --scenario S --robot A``: one car's firmware process (the shell).

Each cycle: sensors from the HAL, then the pure control core, then the motor
command; beacons and telemetry are queued for the Zenoh thread. Two schedulers:

- **timer** (default): absolute deadlines at the control period (``--speed``
  scales them). A cycle that overruns is counted and the missed cycles are
  skipped, never burst through to catch up.
- **lockstep** (``--lockstep``): one step per sensor set from the plant. Step k
  uses its neighbours' beacons of step k-1 (sequence number k // beacon_div),
  waited for with a bound, so runs are deterministic.

Safety: the core's state machine (STANDBY, BALANCING, FAULT) cuts torque on pitch
beyond the limit, on sensor frames missing for 3 periods, on bus-off and on a
motor-driver fault; FAULT needs an explicit re-arm (``--arm`` at start, then
SIGUSR1). On SIGINT/SIGTERM the firmware sends a disable command and exits.
"""
from __future__ import annotations

import argparse
import signal
import sys
import time
from typing import Any

import numpy as np

from comms.messages import Beacon, SafetyMode, Telemetry
from comms.remote import integrate_reference
from firmware_py import core
from firmware_py.observers import Neighbours, RefInput
from firmware_py.safety import Mode, describe_causes
from base.realtime import freeze_heap, normal_scheduling, pin_cpus, set_realtime_priority, sleep_until
from hal.bus import CanConfig, PreparedFrame, open_bus
from hal.car_io import CarIO, SensorSet
from hal.frames import DriverState, FirmwareState, MotorCommand
from sim_plant.params import load_car_params
from base.errors import BusOffError, ConfigError, DualbeaconError, LockstepTimeout
from tools.scenario import Scenario, add_process_arguments, load_scenario

HEARTBEAT_HZ = 10.0
SENSOR_PHASE_S = 0.001   # timer mode: a cycle starts this long after its sensor set is due (default)
TIMER_GRACE_S = 2.0      # timer mode: run this long past --duration (the plant, not the firmware, ends a run)
#: Longest time one step integrates, in control periods (100 ms at 200 Hz): twice the driver's 50 ms
#: watchdog, which has cut the torque (and so faulted the car) long before. A shorter bound would step
#: less time than the wheels' travel in the newest sensor set: a speed error the size of the stall.
MAX_STEP_PERIODS = 20
#: Timer mode: each due sensor set's arrival moves the deadlines by this share of its phase error (as a
#: phase-locked loop), the error clipped to PHASE_CLIP_S: it follows a drift of up to 1000 ppm.
PHASE_GAIN = 0.01
PHASE_CLIP_S = 0.0005
#: Timer mode: the core steps this long (wall time) before each deadline, on the set that arrived by
#: then, and the encoded command waits for the deadline. More than a cold step takes at p99 (0.4-0.6
#: ms on the 2-core VM), less than the launcher's 1.2 ms stagger of the cars' phases, so a car's step
#: does not run into the previous car's deadline (stepping on arrival, all cars at once, did).
COMPUTE_LEAD_S = 0.0009
#: Timer mode: the last this long before a deadline is spun, not slept. A sleeping vCPU's timer
#: wake-up comes 0.2-0.5 ms late at p99 here; awake, the send leaves on time. The spin holds the GIL
#: (the Zenoh threads wait at most this long) and costs ~3 % of a core per car.
SPIN_S = 0.0003
SPIN_SHARE_MAX = 0.1      #: the spin is at most this share of the (wall-clock) period
#: Timer mode: a sensor lag that is not 0 for this many cycles in a row is reset to 0. A late set is a
#: one- or two-cycle event; a lag that stays says the count went wrong (16 frames lost in a row look
#: like none to a 4-bit counter), and the stream is taken as it now is.
LAG_RESYNC_CYCLES = 8
#: A neighbour in these modes is not steering (torque off): it leaves the consensus, as a stale one does.
NOT_CONTROLLING = (SafetyMode.STANDBY, SafetyMode.FAULT)


def add_arguments(p: argparse.ArgumentParser) -> None:
    add_process_arguments(p, lockstep_timeout_s=5.0)
    p.add_argument("--robot", required=True, help="this car's id in the scenario")
    p.add_argument("--arm", action="store_true", help="arm (BALANCING) at the first cycle; SIGUSR1 re-arms later")
    p.add_argument("--sensor-phase-ms", type=float, default=1e3 * SENSOR_PHASE_S, metavar="MS",
                   help="real time: start each cycle this long after its sensor set is due [ms of scenario time], "
                        "within the first 80 %% of the control period (the launcher staggers the cars of one "
                        "machine, so they do not all wake at once)")
    p.add_argument("--spin-us", type=float, default=1e6 * SPIN_S, metavar="US",
                   help="real time: spin, not sleep, the last US microseconds before each deadline, 0 to 1000, at most "
                        "a tenth of the period "
                        "(0: sleep only; the spin holds a core that long a cycle and sends on time when the "
                        "timer wakes late)")


class CarShell:
    """Assembles the core's inputs from the HAL and the beacon link, and acts on its outputs.

    Parameters
    ----------
    sc : Scenario
    robot_id : str
    io : CarIO
        The car's HAL.
    link : comms.link.BeaconLink or None
        Beacons and reference; None for a car that hears no one.
    lockstep : bool
    lockstep_timeout_s : float
    """

    def __init__(self, sc: Scenario, robot_id: str, io: CarIO, link: Any, lockstep: bool,
                 lockstep_timeout_s: float = 5.0) -> None:
        self.sc, self.robot_id, self.io, self.link = sc, robot_id, io, link
        self.lockstep, self.timeout_s = lockstep, lockstep_timeout_s
        robot = next(r for r in sc.robots if r.id == robot_id)
        self.node_id = robot.node_id
        self.cfg = core.make_config(sc, load_car_params(sc.car, sc.source), [robot_id])
        self.state = core.init_state(np.array([robot.x0_m]))
        self.dt = 1.0 / sc.rates.control_hz
        self.beacon_div = int(round(sc.rates.control_hz / sc.rates.beacon_hz))
        self.telemetry_div = int(round(sc.rates.control_hz / sc.rates.telemetry_hz))
        self.hb_div = max(1, int(round(sc.rates.control_hz / HEARTBEAT_HZ)))
        self.hears = sc.topology.hears(sc.robot_ids)[robot_id]
        offsets = {r.id: r.offset_m for r in sc.robots}
        m = len(self.hears)
        self.nb_offsets = np.array([[offsets[j] for j in self.hears]], dtype=np.float64).reshape(1, m)
        # the core's inputs, filled in place every cycle (no allocation on the control path)
        self.nb_x, self.nb_v, self.nb_w = np.zeros((1, m)), np.zeros((1, m)), np.zeros((1, m))
        self.nb_seq: int | None = None   # lockstep: the beacon seq the arrays hold (see neighbours)
        self.inp = core.new_inputs(1)
        self.enc = np.zeros((1, 2), dtype=np.int64)
        self.hears_ref = robot_id in sc.topology.reference_to
        self.k = 0
        self.k_end = 0            # self.k after the previous cycle (before any skipped cycles)
        self.k_before = 0         # self.k_end before the step just taken (what act() publishes on)
        # a step after skipped cycles integrates their time: its configuration (the CSI discretised for
        # it) is made here, as making one in the loop stalls it for ~80 ms (scipy's first expm)
        self.step_configs = [self.cfg] + [core.replace(self.cfg, dt_s=n * self.dt)
                                          for n in range(2, MAX_STEP_PERIODS + 1)]
        self.last_step = int(round(sc.duration_s * sc.rates.control_hz))   # telemetry on the last step too
        self.arm_request = False
        self.sensors_last: SensorSet | None = None
        self.sensor_age_s = 0.0
        self.overruns = 0
        self.loop_period_s = 0.0
        self.compute_s = 0.0
        self.sat_steps = 0
        self.seq = 0
        self.telemetry_seq = 0
        self.out: core.CoreOutputs | None = None
        self.missing: list[str] = []
        self.warm_up()

    def warm_up(self) -> None:
        """Run the compiled core once per step length on a throw-away state, so no cycle is the one that
        loads (or compiles) it: that takes longer than the driver watchdog allows."""
        m = len(self.hears)
        z = np.zeros(1)
        nb = Neighbours(np.zeros((1, m)), np.zeros((1, m)), self.nb_offsets, np.zeros((1, m)))
        inp = core.CoreInputs(z, z, z, np.full(1, 9.81), np.zeros((1, 2), np.int64), np.ones(1, bool), nb,
                              RefInput(z, z, z), np.zeros(1, bool), np.zeros(1, bool), np.ones(1, bool),
                              np.zeros(1, bool))
        for n, cfg in enumerate(self.step_configs, 1):
            core.step(cfg, core.init_state(np.zeros(1)), inp, n * self.dt)

    # ---------------------------------------------------------------- inputs
    def neighbours(self, t_s: float) -> None:
        """Neighbours' observer states into ``self.nb_x/nb_v/nb_w``: exact step k-1 beacons in lockstep,
        fresh ones otherwise.

        In lockstep, step k takes each neighbour's beacon of seq ``k // beacon_div``: the same beacons
        for ``beacon_div`` steps in a row, carried as they are (no age). Those steps keep the arrays of
        the first of them instead of fetching the same beacons again (``self.nb_seq``).
        """
        x, v, w = self.nb_x, self.nb_v, self.nb_w
        if self.link is None or not self.hears:
            w[:] = 0.0
            self.missing = list(self.hears)
            return
        if self.lockstep:
            seq = self.k // self.beacon_div
            if seq == self.nb_seq:
                return
            want = {j: seq for j in self.hears}
            if not self.link.wait_for(want, self.timeout_s):
                raise LockstepTimeout(f"{self.robot_id}: no beacon seq {want} from {self.hears} within "
                                      f"{self.timeout_s:g} s at step {self.k}")
            got, ages = self.link.beacons_at(want), {}
            self.nb_seq = seq
        else:
            snap = self.link.snapshot(self.link.now())
            got, ages = snap.neighbours, snap.ages_s
        w[:] = 0.0
        for i, j in enumerate(self.hears):
            b = got.get(j)
            if b is not None and b.mode not in NOT_CONTROLLING:
                # real time: a beacon is as old as its receive time says (0-20 ms at 50 Hz, plus
                # jitter): carried forward at its own speed. Lockstep uses step k-1's as is, as sim.
                x[0, i] = predict_position(b.obs_x_m, b.obs_v_m_s, ages.get(j, 0.0))
                v[0, i], w[0, i] = b.obs_v_m_s, 1.0
        self.missing = [j for i, j in enumerate(self.hears) if w[0, i] == 0.0]

    def reference(self, t_s: float) -> tuple[float, float, float]:
        """(x_r [m], v_r [m/s], weight) of the remote's reference integrated to t_s: sender time in
        lockstep, receive time otherwise; weight 0 when there is none (or it is stale)."""
        if self.link is None or not self.hears_ref:
            return 0.0, 0.0, 0.0
        if self.lockstep:
            ref = self.link.reference_at(t_s)
            if ref is None:
                return 0.0, 0.0, 0.0
            xr, vr = integrate_reference(ref, t_s - ref.timestamp_s)
        else:
            got = self.link.reference_received()
            now = self.link.now()
            if got is None or now - got[1] > self.link.reference_timeout_s:
                return 0.0, 0.0, 0.0
            xr, vr = integrate_reference(got[0], now - got[1])
        return xr, vr, 1.0

    # ---------------------------------------------------------------- one cycle
    def cycle(self, sensors: SensorSet | None, sensor_age_s: float = 0.0) -> core.CoreOutputs:
        """Step the core on this period's sensors (None: none arrived) and send the command at once
        (:meth:`step`, then :meth:`act`)."""
        self.act(self.step(sensors, sensor_age_s))
        return self.out

    def step(self, sensors: SensorSet | None, sensor_age_s: float = 0.0) -> PreparedFrame:
        """Step the core on this period's sensors (None: none arrived); return the command, encoded, unsent.

        The step integrates the time that really passed since the previous cycle: more than one
        period after an overrun skipped cycles. (Stepping one period there made the estimator read two
        periods of wheel travel as one: a speed spike, then a torque kick.) ``sensor_age_s`` is how
        long before this cycle's time the set was sampled, s (:func:`sensor_lag` periods in real time).
        Sends and publishes nothing: :meth:`act` does.
        """
        t_s = self.k * self.dt
        periods = min(self.k - self.k_end + 1, MAX_STEP_PERIODS)
        self.k_before = self.k_end
        if sensors is not None:
            self.sensors_last = sensors
        s, inp = self.sensors_last, self.inp[0]
        if s is not None:
            imu, enc = s.imu, s.encoders
            inp["gyro_pitch_rad_s"], inp["gyro_yaw_rad_s"] = imu.gyro_pitch_rad_s, imu.gyro_yaw_rad_s
            inp["accel_x_m_s2"], inp["accel_z_m_s2"] = imu.accel_x_m_s2, imu.accel_z_m_s2
            self.enc[0, 0], self.enc[0, 1] = enc.left_counts, enc.right_counts
        status = self.io.last_status
        inp["sensors_valid"] = sensors is not None
        inp["sensor_age_s"] = self.sensor_age_s = sensor_age_s
        inp["bus_off"] = bool(self.io.health().bus_off)
        inp["driver_fault"] = (status is not None and status.state in (DriverState.FAULT, DriverState.WATCHDOG_TRIPPED)
                               and self.state.mode[0] == Mode.BALANCING)
        inp["arm"], self.arm_request = self.arm_request, False
        self.neighbours(t_s)
        inp["ref_x_m"], inp["ref_v_m_s"], inp["ref_weight"] = self.reference(t_s)
        self.state, out = core.step_packed(self.step_configs[periods - 1], self.state, self.inp, self.enc, self.nb_x,
                                           self.nb_v, self.nb_offsets, self.nb_w, periods * self.dt)
        self.out = out
        self.sat_steps += int(out.saturated[0])
        self.k += 1
        self.k_end = self.k
        return self.io.prepare_motor(MotorCommand(self.node_id, float(out.torque_left_nm[0]),
                                                  float(out.torque_right_nm[0]), bool(out.enable[0])))

    def act(self, cmd: PreparedFrame) -> None:
        """Send the command of the step just taken, then its beacon, telemetry and heartbeat when due.

        A beacon goes when k reaches a multiple of beacon_div, telemetry and heartbeat when k - 1 does;
        after skipped cycles, when one passed since the previous cycle.
        """
        self.io.send_motor(cmd)
        k, k_before, t_s = self.k, self.k_before, (self.k - 1) * self.dt
        if k // self.beacon_div > k_before // self.beacon_div:
            self.publish_beacon(t_s)
        if (k - 1) // self.telemetry_div > (k_before - 1) // self.telemetry_div or k == self.last_step:
            self.publish_telemetry(t_s)
        if (k - 1) // self.hb_div > (k_before - 1) // self.hb_div:
            self.io.send_heartbeat(FirmwareState(int(self.out.mode[0])))

    # ---------------------------------------------------------------- outputs (queued, off this thread)
    def beacon_mode(self) -> Any:
        mode = int(self.state.mode[0])
        if mode == Mode.FAULT:
            return SafetyMode.FAULT
        if mode == Mode.STANDBY:
            return SafetyMode.STANDBY
        if self.out is not None and bool(self.out.isolated[0]):
            return SafetyMode.STOPPING
        return SafetyMode.DEGRADED if self.missing else SafetyMode.BALANCING

    def publish_beacon(self, t_s: float, mode: Any = None) -> None:
        if self.link is None:
            return
        st = self.state
        self.link.publish_beacon(Beacon(t_s, self.robot_id, self.seq, float(st.x_m[0]), float(st.v_m_s[0]),
                                        float(st.obs_x_m[0]), float(st.obs_v_m_s[0]),
                                        self.beacon_mode() if mode is None else mode))
        self.seq += 1

    def publish_telemetry(self, t_s: float) -> None:
        if self.link is None or self.out is None:
            return
        o = self.out
        fields = {"mode_code": float(o.mode[0]), "fault_cause": float(o.cause[0]),
                  "obs_x_m": float(o.obs_x_m[0]), "obs_v_m_s": float(o.obs_v_m_s[0]),
                  "desired_x_m": float(o.desired[0, 0]), "desired_v_m_s": float(o.desired[0, 1]),
                  "desired_pitch_rad": float(o.desired[0, 2]), "desired_pitch_rate_rad_s": float(o.desired[0, 3]),
                  "csi_eta1": float(o.csi_eta[0, 0]), "csi_eta2": float(o.csi_eta[0, 1]),
                  "est_x_m": float(o.est_x_m[0]), "est_v_m_s": float(o.est_v_m_s[0]),
                  "est_pitch_rad": float(o.est_pitch_rad[0]),
                  "torque_left_nm": float(o.torque_left_nm[0]), "torque_right_nm": float(o.torque_right_nm[0]),
                  "saturated_steps": float(self.sat_steps),
                  "steps": float(self.k), "loop_period_s": self.loop_period_s, "compute_s": self.compute_s,
                  "overruns": float(self.overruns), "degraded": float(bool(self.missing)),
                  "sensor_age_s": self.sensor_age_s}
        self.link.publish_telemetry(Telemetry(t_s, self.robot_id, self.telemetry_seq, self.beacon_mode(),
                                              tuple(self.missing), fields))
        self.telemetry_seq += 1

    def initial_beacon(self) -> None:
        """Beacon seq 0 with the start state: what neighbours' step 0 uses (as in ``sim``). A car that arms
        at its first step says BALANCING already, so its neighbours count it from step 0 on."""
        self.publish_beacon(0.0, SafetyMode.BALANCING if self.arm_request else None)

    def listeners(self) -> set[str]:
        """Cars that hear this one (they must be subscribed before its first beacon)."""
        hears = self.sc.topology.hears(self.sc.robot_ids)
        return {r for r, h in hears.items() if self.robot_id in h}

    def stop_motors(self) -> None:
        try:
            self.io.write_motor(MotorCommand(self.node_id, 0.0, 0.0, False))
        except DualbeaconError:
            pass


def predict_position(x_m: float, v_m_s: float, age_s: float) -> float:
    """A neighbour's observer position carried forward ``age_s`` seconds at its speed [m].

    Ages outside 0..0.2 s are clipped (a clock step, or a stale beacon the table will drop anyway).
    """
    return x_m + v_m_s * min(max(age_s, 0.0), 0.2)


def latest_sensors(io: CarIO) -> SensorSet | None:
    """The newest complete sensor set already queued (older ones are dropped); its ``periods`` adds
    those of the dropped sets, so it counts the sample periods since the set the caller used last."""
    last, periods = None, 0
    while True:
        s = io.read_sensors(0.0)
        if s is None:
            if last is not None:
                last.periods = periods
            return last
        last, periods = s, periods + s.periods


def newest_of(early: SensorSet | None, later: SensorSet | None) -> SensorSet | None:
    """The newer of two consecutive reads' sets, its ``periods`` counting both (``later`` came after
    ``early``; either may be None)."""
    if early is None:
        return later
    if later is None:
        return early
    later.periods += early.periods
    return later


def sensor_lag(lag: int, cycles: int, sensors: SensorSet | None) -> int:
    """How many periods older than its cycle's due set the set in use is, after one more cycle.

    Parameters
    ----------
    lag : int
        The lag at the previous cycle, periods.
    cycles : int
        Periods since the previous cycle (1, or more after skipped cycles).
    sensors : SensorSet or None
        This cycle's set (``periods`` samples after the previous one), or None when none arrived.

    Returns
    -------
    int
        ``lag + cycles - periods``, clipped to -2..MAX_STEP_PERIODS. 0 normally; 1 when this period's
        set is late and the previous one is used again (or is still the newest); -1 when a cycle that
        started late read the next period's set.
    """
    lag += cycles - (0 if sensors is None else sensors.periods)
    return min(max(lag, -2), MAX_STEP_PERIODS)


def run_timer(shell: CarShell, steps: int, speed: float, stop: list[bool], first: SensorSet | None = None,
              first_rx_s: float | None = None, end_step: int | None = None, end_after_missing: int = 2,
              phase_s: float = SENSOR_PHASE_S, spin_s: float = SPIN_S) -> bool:
    """Fixed-rate loop on absolute deadlines; overruns are counted and missed cycles skipped.

    The deadlines are phased ``phase_s`` (scenario time) after the sensor stream (the first set's
    arrival), so each cycle reads a set sampled just before it and its command reaches the driver
    before the next period: the one-sample delay the controller is designed for. The core steps
    ``COMPUTE_LEAD_S`` before the deadline, or as the period's set comes in when it is later
    (:func:`due_sensors`); the encoded command is sent at the deadline (its last ``spin_s`` spun), so its
    timing on the bus is the loop's wake-up alone. A cycle whose set is late steps and sends at once.

    Each cycle tells the core how many periods older than due its sensor set is (:func:`sensor_lag`,
    from the sets' rolling counters), so a stale or early set is not read as a speed change; a cycle
    after skipped ones steps the time they took. The deadlines follow the sensor stream: each due set's
    arrival pulls them by ``PHASE_GAIN`` of its phase error, so a sensor clock that drifts from ours
    (a real car's IMU node) never slips a period.

    From ``end_step`` on (the scenario's duration; the steps after it are the grace period in which the
    plant, which ends the run, finishes), ``end_after_missing`` periods in a row without sensors end
    the loop: the plant has stopped. The caller passes one period fewer than the sensor timeout, so a
    normal end is not reported as a FAULT. Returns True when the loop ended that way.
    """
    period = shell.dt / speed
    phase = phase_s / speed
    lead = min(COMPUTE_LEAD_S, phase)
    spin_s = min(spin_s, SPIN_SHARE_MAX * period)   # --speed 10: not a spin through most of the period
    now = time.monotonic()
    next_t = (now if first_rx_s is None else first_rx_s) + phase
    while next_t <= now:          # the first set may have waited in the queue: keep its phase, skip its time
        next_t += period
    last_start = None
    missing = 0
    lag, cycles, lagging = 0, 1, 0
    while shell.k < steps and not stop[0]:
        # Step the core `lead` before the deadline on the set in by then (the plant sends it ~phase before
        # the deadline), encode the command, and at the deadline only send it: it then leaves on time, not
        # after a sensor decode, a core step and an encode, each slow just after a wake-up (docs/sitl.md).
        if first is None:
            sleep_until(next_t - lead)
        sensors = due_sensors(shell.io, next_t, lag, cycles, first)
        lag = 0 if first is not None else sensor_lag(lag, cycles, sensors)   # the first set sets the phase
        lagging = lagging + 1 if lag else 0
        if lagging >= LAG_RESYNC_CYCLES:
            lag = lagging = 0
        first = None
        missing = 0 if sensors is not None else missing + 1
        if end_step is not None and shell.k >= end_step and missing >= end_after_missing:
            return True
        ready = time.monotonic()
        if sensors is not None and lag == 0:       # this period's set: keep the deadlines phased on it
            err = sensors.timestamp_s - (time.time() - ready) - (next_t - phase)
            next_t += PHASE_GAIN * min(max(err, -PHASE_CLIP_S), PHASE_CLIP_S)
        cmd = shell.step(sensors, lag * shell.dt)
        shell.compute_s = time.monotonic() - ready
        sleep_until(next_t, spin_s)
        start = time.monotonic()
        shell.loop_period_s = 0.0 if last_start is None else start - last_start
        last_start = start
        shell.act(cmd)
        next_t += period
        cycles = 1
        late = time.monotonic() - next_t
        if late > 0:                                           # overrun: skip, don't burst
            missed = int(late // period) + 1
            shell.overruns += missed
            shell.k += missed                                  # the skipped cycles' time still passes
            next_t += missed * period
            cycles += missed
    return False




def due_sensors(io: CarIO, deadline: float, lag: int, cycles: int, first: SensorSet | None = None) -> SensorSet | None:
    """The newest sensor set, returned as soon as it is this period's, else at ``deadline``.

    Parameters
    ----------
    io : CarIO
    deadline : float
        The cycle's deadline, s of ``time.monotonic()``.
    lag, cycles : int
        As for :func:`sensor_lag`: the set is this period's once its lag would be 0 or less.
    first : SensorSet or None
        The start-up's set, taken as this period's.

    Returns
    -------
    SensorSet or None
        None when none arrived by the deadline. A set already queued but older than due (one that came
        late, after its own cycle) does not end the wait: the due one may still come before the deadline.
    """
    sensors = newest_of(first, latest_sensors(io))
    while first is None and sensor_lag(lag, cycles, sensors) > 0:
        wait = deadline - time.monotonic()
        got = io.read_sensors(wait) if wait > 0 else None
        if got is None:
            break
        sensors = newest_of(sensors, newest_of(got, latest_sensors(io)))
    return sensors


def start_up(shell: CarShell, link: Any, timeout_s: float, wait_peers: set[str], stop: list[bool]) -> SensorSet | None:
    """Wait until the cars that hear this one (and ``wait_peers``) are present, then say "ready" until
    the plant's first sensor set arrives; publish beacon seq 0 and return that sensor set.

    A car's liveliness token is declared after its subscriptions, so once its token is seen here,
    this session knows its subscriptions and beacon seq 0 will reach it.

    Raises
    ------
    LockstepTimeout
        When the peers or the plant do not show up within ``timeout_s``.
    """
    end = time.monotonic() + timeout_s
    need = (shell.listeners() | wait_peers) if link is not None else set()
    while need - link.alive_peers() if link is not None else False:
        if time.monotonic() > end or stop[0]:
            raise LockstepTimeout(f"{shell.robot_id}: peers {sorted(need - link.alive_peers())} not present within "
                                  f"{timeout_s:g} s")
        time.sleep(0.02)
    while not stop[0]:
        shell.io.send_heartbeat(FirmwareState.STANDBY)  # "ready": the plant starts when every car said so
        sensors = shell.io.read_sensors(0.1)
        if sensors is not None:
            shell.initial_beacon()
            if link is not None and shell.hears_ref and shell.lockstep:
                link.wait_reference(shell.timeout_s)
            return sensors
        if time.monotonic() > end:
            raise LockstepTimeout(f"{shell.robot_id}: no sensor frames from the plant within {timeout_s:g} s")
    return None


def run_lockstep(shell: CarShell, steps: int, timeout_s: float, stop: list[bool],
                 first: SensorSet | None = None) -> None:
    """One step per sensor set; the plant paces the run."""
    while shell.k < steps and not stop[0]:
        sensors, first = (first, None) if first is not None else (shell.io.read_sensors(timeout_s), None)
        if sensors is None:
            if shell.k == 0:
                raise LockstepTimeout(f"{shell.robot_id}: no sensor frames from the plant within {timeout_s:g} s")
            return  # the plant finished (or died): the launcher decides which
        start = time.monotonic()
        shell.cycle(sensors)
        shell.compute_s = time.monotonic() - start




def open_link(sc: Scenario, robot_id: str, args: argparse.Namespace, clock: Any) -> Any:
    if args.no_zenoh:
        return None
    from comms.link import BeaconLink
    from comms.session import ZenohConfig

    cfg = ZenohConfig.from_dict(sc.zenoh, listen=args.zenoh_listen, connect=args.zenoh_connect)
    return BeaconLink(cfg, sc.fleet, robot_id, sc.topology.hears(sc.robot_ids)[robot_id],
                      robot_id in sc.topology.reference_to, beacon_period_s=1.0 / sc.rates.beacon_hz, clock=clock)


def main(args: argparse.Namespace) -> int:
    sc = load_scenario(args.scenario).with_overrides(args.duration, args.seed)
    if args.robot not in sc.robot_ids:
        raise ConfigError(sc.source, "robots", f"a robot with id {args.robot!r}", sc.robot_ids)
    period_ms = 1e3 / sc.rates.control_hz
    if not 0.0 <= args.sensor_phase_ms <= 0.8 * period_ms:
        raise ConfigError("command line", "--sensor-phase-ms", f"0 to {0.8 * period_ms:g} ms (80 % of the "
                          f"{period_ms:g} ms control period)", args.sensor_phase_ms)
    if not 0.0 <= args.spin_us <= 1000.0:
        raise ConfigError("command line", "--spin-us", "0 to 1000 us", args.spin_us)
    stop = [False]
    bus = open_bus(CanConfig.resolve(sc.can or None, sc.source, args.bus))
    t_ref = time.monotonic()
    shell: CarShell | None = None
    # lockstep: staleness on the simulated clock; timer mode: on the (scaled) wall clock
    clock = (lambda: shell.k * shell.dt if shell is not None else 0.0) if args.lockstep else (lambda: (time.monotonic() - t_ref) * args.speed)
    link = open_link(sc, args.robot, args, clock)
    # The sensor nodes send once a control period (of wall time: / speed). Lockstep pairs by
    # construction, and there a plant descheduled between a car's two frames must not split the pair.
    io = CarIO(bus, next(r.node_id for r in sc.robots if r.id == args.robot),
               sample_period_s=None if args.lockstep else 1.0 / (sc.rates.control_hz * args.speed))
    io.filter_own_node()  # on socketcan in the kernel: other cars' frames never wake this process
    shell = CarShell(sc, args.robot, io, link, args.lockstep, args.lockstep_timeout)
    shell.arm_request = bool(args.arm)

    def on_stop(signum: int, _frame: Any) -> None:
        stop[0] = True

    def on_rearm(signum: int, _frame: Any) -> None:
        shell.arm_request = True

    signal.signal(signal.SIGTERM, on_stop)
    signal.signal(signal.SIGINT, on_stop)
    signal.signal(signal.SIGUSR1, on_rearm)
    steps = int(round(sc.duration_s * sc.rates.control_hz))
    freeze_heap()
    # real-time scheduling only now, for every thread: the start-up above (CarShell's warm-up, the
    # collection) must not run under SCHED_FIFO beside other real-time loops (base/realtime.py)
    sched = set_realtime_priority(args.rt_priority, args.nice, args.slice_us * 1e-6, args.batch) + pin_cpus(args.cpus)
    print(f"firmware {args.robot}: node {shell.node_id}, bus {bus.interface}:{bus.channel} ({bus.reason}; node filter "
          f"{'in the kernel' if bus.kernel_filtered else 'in the HAL'}), hears "
          f"{shell.hears or 'no one'}{' + reference' if shell.hears_ref else ''}, "
          f"{'lockstep' if args.lockstep else 'timer'}, {sched}", file=sys.stderr, flush=True)
    code = 0
    plant_ended = False
    try:
        first = start_up(shell, link, args.ready_timeout, set(args.wait_peer or []), stop)
        if args.lockstep:
            run_lockstep(shell, steps, args.lockstep_timeout, stop, first)
        else:
            # the plant ends the run: keep controlling a little past it rather than stop the motors first
            # phase the deadlines on the first set's receive time (bus clock: time.time())
            rx_mono = time.monotonic() - (time.time() - first.timestamp_s) if first is not None else None
            plant_ended = run_timer(shell, steps + int(TIMER_GRACE_S * sc.rates.control_hz), args.speed, stop, first,
                                    rx_mono, end_step=steps,
                                    end_after_missing=max(1, sc.limits.sensor_timeout_periods - 1),
                                    phase_s=1e-3 * args.sensor_phase_ms, spin_s=1e-6 * args.spin_us)
    except BusOffError as exc:
        print(f"firmware {args.robot}: bus-off: {exc}; torque cut", file=sys.stderr)
        code = 1
    finally:
        shell.stop_motors()
        normal_scheduling()   # the teardown from here on must not hold a CPU from other real-time loops
        mode = Mode(int(shell.state.mode[0])).name
        if mode == "FAULT" and shell.out is not None:
            mode += f" (cause: {describe_causes(int(shell.out.cause[0]))})"
        counters = link.counters() if link is not None else {}
        why = "; the plant ended the run" if plant_ended else ""
        print(f"firmware {args.robot}: stopped at step {shell.k} in {mode}{why}; overruns {shell.overruns}; "
              f"rejected CAN "
              f"{ {k: v for k, v in (shell.io.rejected | {'malformed': bus.health().rx_malformed}).items() if v} or 'none'}; "
              f"unpaired sensor samples "
              f"{shell.io.unpaired_samples}; beacons "
              f"{ {k: v for k, v in counters.get('rejected', {}).items() if v} or 'none rejected'}",
              file=sys.stderr, flush=True)
        if link is not None:
            link.close()
        bus.close()
    return code
