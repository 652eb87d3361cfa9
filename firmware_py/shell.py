"""The firmware's shell around the pure core: one car's cycle, its readings and its outputs.

A cycle is :meth:`CarShell.step` (read the world into a :class:`firmware_py.inputs.CycleInputs`,
pack it, step the core, encode the command) then :meth:`CarShell.act` (send the command, publish
beacon, telemetry and heartbeat when due). The schedulers that call them are in
:mod:`firmware_py.loops`.
"""
from __future__ import annotations

from typing import Mapping, cast

import numpy as np

from base.errors import ConfigError, DualbeaconError, LockstepTimeout
from comms.impair import STALE_PERIODS, Impairment, max_lag_seqs
from comms.link import HISTORY
from comms.messages import Beacon, Reference, SafetyMode, Telemetry
from comms.security import rejection_fields
from firmware_py import core
from firmware_py.commands import CommandHandler
from firmware_py.prearm import ArmState
from firmware_py.inputs import CoreInputPack, CycleInputs
from firmware_py.link_port import LockstepLink, RealTimeLink
from firmware_py.observers import Neighbours, RefInput
from firmware_py.safety import Mode
from firmware_py.sdnotify import Notifier
from firmware_py.sensor_stream import MAX_STEP_PERIODS
from hal.bus import PreparedFrame
from hal.car_io import FirmwareIO, SensorSet
from hal.frames import DriverState, FirmwareState, MotorCommand
from base.config import Scenario
from base.fleet import Calibration

HEARTBEAT_HZ = 10.0
#: The CAN heartbeat's state of each core mode: HOLD drives (balancing), KILLED is off.
HEARTBEAT_STATE = {Mode.STANDBY: FirmwareState.STANDBY, Mode.BALANCING: FirmwareState.BALANCING,
                   Mode.FAULT: FirmwareState.FAULT, Mode.HOLD: FirmwareState.BALANCING,
                   Mode.KILLED: FirmwareState.STANDBY}
#: Driver states that make a BALANCING car fault.
DRIVER_FAULTS = (DriverState.FAULT, DriverState.WATCHDOG_TRIPPED)


class CarShell:
    """Assembles the core's inputs from the HAL and the beacon link, and acts on its outputs.

    Parameters
    ----------
    sc : Scenario
    robot_id : str
    io : FirmwareIO
        The car's HAL.
    link : LockstepLink (lockstep), RealTimeLink (real time) or None
        Beacons and reference; None for a car that hears no one.
    lockstep : bool
    lockstep_timeout_s : float
        Longest wait for the neighbours' beacons of a step, s.
    """

    def __init__(self, sc: Scenario, robot_id: str, io: FirmwareIO, link: LockstepLink | RealTimeLink | None,
                 lockstep: bool, lockstep_timeout_s: float = 5.0, calibration: Calibration | None = None) -> None:
        self.sc, self.robot_id, self.io, self.link = sc, robot_id, io, link
        self.lockstep, self.timeout_s = lockstep, lockstep_timeout_s
        robot = next(r for r in sc.robots if r.id == robot_id)
        self.node_id = robot.node_id
        self.cfg = core.make_config(sc, sc.car_of(robot_id), [robot_id], calibration)   # the car file's
        self.state = core.init_state(np.array([robot.x0_m]))
        self.dt = 1.0 / sc.rates.control_hz
        self.beacon_div = int(round(sc.rates.control_hz / sc.rates.beacon_hz))
        self.telemetry_div = int(round(sc.rates.control_hz / sc.rates.telemetry_hz))
        self.hb_div = max(1, int(round(sc.rates.control_hz / HEARTBEAT_HZ)))
        self.hears = sc.topology.hears(sc.robot_ids)[robot_id]
        offsets = {r.id: r.offset_m for r in sc.robots}
        # the core's inputs, filled in place every cycle (no allocation on the control path)
        self.pack = CoreInputPack(self.hears, [offsets[j] for j in self.hears])
        self.nb_seq: int | None = None   # lockstep: the beacon seq the pack holds (see read_neighbours)
        self.hears_ref = robot_id in sc.topology.reference_to
        # -- network conditions (comms/impair.py): this car decides what it lost, as sim does
        self.impair = None if sc.network.ideal and sc.remote.mode == "all" else Impairment(sc)
        self.nb_key: tuple[object, ...] | None = None
        if self.impair is not None and max_lag_seqs(sc.network, sc.rates.beacon_hz) + STALE_PERIODS >= HISTORY:
            raise ConfigError(sc.source, "network.latency_s",
                              f"a delay the lockstep link can hold ({HISTORY} beacons)", sc.network.default.latency_s)
        if self.impair is not None:   # draw the model now, not in the first cycle
            for j in self.hears:
                self.impair.links(j, robot_id)
            self.impair.gates(robot_id)
        self.k = 0
        self.k_end = 0            # self.k after the previous cycle (before any skipped cycles)
        self.k_before = 0         # self.k_end before the step just taken (what act() publishes on)
        # a step after skipped cycles integrates their time: its configuration (the CSI discretised for
        # it) is made here, as making one in the loop stalls it for ~80 ms (scipy's first expm)
        self.step_configs = [self.cfg] + [core.replace(self.cfg, dt_s=n * self.dt)
                                          for n in range(2, MAX_STEP_PERIODS + 1)]
        self.last_step = int(round(sc.duration_s * sc.rates.control_hz))   # telemetry on the last step too
        self.arm_request = False
        self.sensor_age_s = 0.0
        self.overruns = 0
        self.loop_period_s = 0.0
        self.compute_s = 0.0
        self.sat_steps = 0
        self.seq = 0
        self.telemetry_seq = 0
        self.out: core.CoreOutputs | None = None
        self.notifier: Notifier | None = None
        self.commands = CommandHandler(sc, robot_id, self.hears, lockstep)
        self.warm_up()

    @property
    def missing(self) -> list[str]:
        """The neighbours the last step had no usable beacon of."""
        return self.pack.missing

    def warm_up(self) -> None:
        """Run the compiled core once per step length on a throw-away state, so no cycle is the one that
        loads (or compiles) it: that takes longer than the driver watchdog allows."""
        m = len(self.hears)
        z = np.zeros(1)
        nb = Neighbours(np.zeros((1, m)), np.zeros((1, m)), self.pack.nb_offsets, np.zeros((1, m)))
        inp = core.CoreInputs(z, z, z, np.full(1, 9.81), np.zeros((1, 2), np.int64), np.ones(1, bool), nb,
                              RefInput(z, z, z), np.zeros(1, bool), np.zeros(1, bool), np.ones(1, bool),
                              np.zeros(1, bool))
        for n, cfg in enumerate(self.step_configs, 1):
            core.step(cfg, core.init_state(np.zeros(1)), inp, n * self.dt)

    # ---------------------------------------------------------------- one cycle
    def cycle(self, sensors: SensorSet | None, sensor_age_s: float = 0.0) -> core.CoreOutputs | None:
        """Step the core on this period's sensors (None: none arrived) and send the command at once
        (:meth:`step`, then :meth:`act`)."""
        self.act(self.step(sensors, sensor_age_s))
        return self.out

    def step(self, sensors: SensorSet | None, sensor_age_s: float = 0.0) -> PreparedFrame:
        """Read this cycle's inputs (waiting for beacons in lockstep), step the core; return the command,
        encoded, unsent (:meth:`read_inputs`, then :meth:`step_on`)."""
        return self.step_on(self.read_inputs(sensors, sensor_age_s))

    def step_on(self, got: CycleInputs) -> PreparedFrame:
        """Step the core on one cycle's readings (pure but for the command's encoding): return the command.

        The step integrates the time that really passed since the previous cycle: more than one
        period after an overrun skipped cycles (stepping one period there would read two periods of
        wheel travel as one: a speed spike, then a torque kick). Sends and publishes nothing:
        :meth:`act` does.
        """
        periods = min(self.k - self.k_end + 1, MAX_STEP_PERIODS)
        self.k_before = self.k_end
        p = self.pack
        p.fill(got, int(self.state.mode[0]))   # an int: numpy's int8 == IntEnum takes ~20 us
        self.sensor_age_s = got.sensor_age_s
        self.state, out = core.step_packed(self.step_configs[periods - 1], self.state, p.inp, p.enc, p.nb_x,
                                           p.nb_v, p.nb_offsets, p.nb_w, periods * self.dt)
        self.out = out
        self.sat_steps += int(out.saturated[0])
        self.k += 1
        self.k_end = self.k
        return self.io.prepare_motor(MotorCommand(self.node_id, float(out.torque_left_nm[0]),
                                                  float(out.torque_right_nm[0]), bool(out.enable[0])))

    # ---------------------------------------------------------------- inputs (I/O)
    def read_inputs(self, sensors: SensorSet | None, sensor_age_s: float = 0.0) -> CycleInputs:
        """Read the world for step ``k``: bus and driver health, the re-arm request, beacons, reference.

        Parameters
        ----------
        sensors : SensorSet or None
            This period's set (None: none arrived).
        sensor_age_s : float
            How long before this cycle's time the set was sampled, s.

        Raises
        ------
        LockstepTimeout
            Lockstep: a neighbour's beacon of the step did not come within ``lockstep_timeout_s``.
        """
        status = self.io.last_status
        bus_off = bool(self.io.health().bus_off)
        driver_fault = status is not None and status.state in DRIVER_FAULTS
        arm, self.arm_request = self.arm_request, False
        beacons, ages = self.read_neighbours()
        ref, ref_age = self.read_reference(self.k * self.dt)
        self.commands.heard(beacons)
        st = self.state
        rate = (sensors.imu.gyro_pitch_rad_s - float(st.gyro_bias_rad_s[0])) if sensors is not None else 0.0
        fault = bus_off or driver_fault or int(st.missed[0]) >= self.sc.limits.sensor_timeout_periods
        r_arm, stop, kill = self.commands.events(
            self.link, self.k, ArmState(float(st.pitch_rad[0]), rate, float(st.v_m_s[0]), True,
                                        sensor_age_s if sensors is not None else None, (), fault),
            int(st.mode[0]) == Mode.BALANCING, int(st.mode[0]) in (Mode.BALANCING, Mode.HOLD))
        return CycleInputs(sensors, sensor_age_s, bus_off, driver_fault, arm or r_arm, beacons, ages, ref, ref_age,
                           stop, kill)

    def read_neighbours(self) -> tuple[Mapping[str, Beacon] | None, Mapping[str, float]]:
        """The neighbours' beacons for step ``k`` and their ages [s]: exact step k-1 beacons in lockstep,
        the freshest otherwise; None when lockstep keeps the previous step's.

        In lockstep, step k takes each neighbour's beacon of seq ``k // beacon_div``: the same beacons
        for ``beacon_div`` steps in a row, carried as they are (no age), fetched once (``nb_seq``).
        """
        if self.link is None or not self.hears:
            return {}, {}
        if not self.lockstep:
            snap = cast(RealTimeLink, self.link).snapshot(cast(RealTimeLink, self.link).now())
            return snap.neighbours, snap.ages_s
        link = cast(LockstepLink, self.link)
        if self.impair is not None and not self.impair.beacons_ideal:
            return self.read_impaired(link)
        seq = self.k // self.beacon_div
        if seq == self.nb_seq:
            return None, {}
        want = {j: seq for j in self.hears}
        if not link.wait_for(want, self.timeout_s):
            raise LockstepTimeout(f"{self.robot_id}: no beacon seq {want} from {self.hears} within "
                                  f"{self.timeout_s:g} s at step {self.k}")
        self.nb_seq = seq
        return link.beacons_at(want), {}

    def read_impaired(self, link: LockstepLink) -> tuple[Mapping[str, Beacon] | None, Mapping[str, float]]:
        """Lockstep under network conditions: per neighbour, the newest beacon the model says has arrived
        by step ``k`` (none when lost so far or stale), and its extra age [s]; waits only for those."""
        k, imp = self.k, cast(Impairment, self.impair)
        want: dict[str, int] = {}
        ages: dict[str, float] = {}
        for j in self.hears:
            s, fresh = imp.links(j, self.robot_id).at(k)
            if fresh:
                want[j], ages[j] = s, imp.extra_age_s(k, s)
        key = (tuple(want.items()), tuple(ages.values()))
        if key == self.nb_key:
            return None, {}
        if want and not link.wait_for(want, self.timeout_s):
            raise LockstepTimeout(f"{self.robot_id}: no beacon seq {want} from {self.hears} within "
                                  f"{self.timeout_s:g} s at step {self.k}")
        self.nb_key = key
        return link.beacons_at(want), ages

    def read_reference(self, t_s: float) -> tuple[Reference | None, float]:
        """The remote's reference and how long to integrate it [s]: the latest stamped by ``t_s`` in
        lockstep, the last received (unless stale) otherwise; None when there is none."""
        if self.link is None or not self.hears_ref:
            return None, 0.0
        if self.impair is not None and not self.impair.hears_reference(self.robot_id, int(round(t_s / self.dt))):
            return None, 0.0     # the remote is on another car, or this period's reference is lost
        if self.lockstep:
            ref = cast(LockstepLink, self.link).reference_at(t_s)
            return (None, 0.0) if ref is None else (ref, t_s - ref.timestamp_s)
        link = cast(RealTimeLink, self.link)
        got = link.reference_received()
        now = link.now()
        if got is None or now - got[1] > link.reference_timeout_s:
            return None, 0.0
        return got[0], now - got[1]

    # ---------------------------------------------------------------- outputs (queued, off this thread)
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
        if (k - 1) // self.hb_div > (k_before - 1) // self.hb_div and self.out is not None:
            self.io.send_heartbeat(HEARTBEAT_STATE[int(self.out.mode[0])])
            if self.notifier is not None:   # the supervisor's watchdog: only a running loop pings it
                self.notifier.ping()

    def beacon_mode(self) -> SafetyMode:
        mode = int(self.state.mode[0])
        if mode == Mode.FAULT:
            return SafetyMode.FAULT
        if mode == Mode.STANDBY:
            return SafetyMode.STANDBY
        if mode == Mode.HOLD:
            return SafetyMode.HOLD
        if mode == Mode.KILLED:
            return SafetyMode.KILLED
        if self.out is not None and bool(self.out.isolated[0]):
            return SafetyMode.STOPPING
        return SafetyMode.DEGRADED if self.missing else SafetyMode.BALANCING

    def publish_beacon(self, t_s: float, mode: SafetyMode | None = None) -> None:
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
        fields.update(rejection_fields(self.link))   # what the link refused, by reason
        fields.update(self.commands.fields())        # the remote's commands: refusals, dead-man stops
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
        """Send a disabled, zero-torque command (errors ignored: this is the way out)."""
        try:
            self.io.write_motor(MotorCommand(self.node_id, 0.0, 0.0, False))
        except DualbeaconError:
            pass
