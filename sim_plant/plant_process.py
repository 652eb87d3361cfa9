"""``dualbeacon plant --scenario S``: the physics and every car's emulated CAN nodes.

Each control period the plant samples every car's IMU and encoders and sends them
as CAN frames (through the DBC and the E2E counters and CRC), takes the motor
commands that arrived, runs each motor driver's watchdog and integrates the
physics one control period. Ground truth goes out on Zenoh, every step of the whole fleet, a
``PlantTruthBatch`` every few steps (``dualbeacon/<fleet>/plant``), for the recorder.

- Real-time mode steps on absolute wall-clock deadlines (``--speed`` scales them).
- Lockstep mode steps once every car's command for the step has arrived, one step in
  flight (see :func:`run_lockstep`). A car that
  does not answer within ``--lockstep-timeout`` ends the run with an error naming it
  (a dead firmware never hangs the run).
"""
from __future__ import annotations

import argparse
import math
import signal
import sys
import time
from typing import Any

import numpy as np

from hal.bus import CanConfig, open_bus
from hal.car_io import PlantBusIO
from hal.frames import DriverState, NodeRole, SensorNodeState
from hal.errorframes import CAN_ERR_BUSOFF, CAN_ERR_CNT, error_frame
from sim_plant.bench import MODES as BENCH_MODES, Bench
from sim_plant.car_faults import CarFaults, faults_for, parse_fault_args, parse_fault_block
from sim_plant.nodes import MotorDriver, applied_torques, faulty_sensors, sensor_samples
from sim_plant.params import CarTruth, truths_for
from sim_plant.physics import rk4_advance
from sim_plant.plant import Plant
from base.errors import LockstepTimeout
from base.config import Scenario
from base.fleet import load_fleet
from base.procargs import add_process_arguments

HEARTBEAT_HZ = 10.0
STATUS_HZ = 50.0
#: Liveliness token the plant declares when its step 0 begins: ``dualbeacon/<fleet>/alive/plant``.
PLANT_TOKEN = "plant"


def add_arguments(p: argparse.ArgumentParser) -> None:
    add_process_arguments(p, lockstep_timeout_s=2.0)
    from comms import security  # --keys DIR | --insecure

    security.add_arguments(p)
    p.add_argument("--fault", action="append", default=[], metavar="ROBOT:KIND[=VALUE]",
                   help="emulate a real car's fault (sim_plant/car_faults.py): missing_node=imu, "
                        "reversed_motor=left, reversed_encoder=right, stuck_encoder=left, gyro_bias=0.02, "
                        "mount_pitch=0.03, radius_left=1.01, ignore_watchdog, bus_off")
    p.add_argument("--bench", choices=BENCH_MODES, default=None,
                   help="hold the cars on the bench: stand (wheels off the ground) or push (rolled along "
                        "the floor on a signal; sim_plant/bench.py)")
    p.add_argument("--no-wait", action="store_true",
                   help="step without waiting for the firmwares (bench tools talk to the nodes alone)")


#: Error frames the plant sends for an emulated bus-off: every this many seconds.
BUS_OFF_EVERY_S = 0.5


class PlantNodes:
    """The plant and the emulated nodes of every car; one :meth:`step` per control period."""

    def __init__(self, sc: Scenario, io: PlantBusIO, publish: Any = None,
                 faults: dict[str, CarFaults] | None = None, bench: str | None = None) -> None:
        self.sc = sc
        self.io = io
        self.publish = publish
        cars = truths_for(sc)
        self.plant = Plant(cars, np.array([r.x0_m for r in sc.robots]), sc.seed, sc.noise, sc.rates.plant_hz,
                           sc.rates.control_hz)
        self.ids = sc.robot_ids
        self.nodes = [r.node_id for r in sc.robots]
        self.node_index = {n: i for i, n in enumerate(self.nodes)}
        self.faults = faults_for(sc.robot_ids, faults or {})
        self.drivers = [MotorDriver(n, ignore_watchdog=f.ignore_watchdog) for n, f in zip(self.nodes, self.faults)]
        self.bench = None if bench is None else Bench(cars, bench, sc.seed, sc.noise)
        self._stuck: np.ndarray | None = None
        self._counters: dict[tuple[int, str], int] = {}   # rolling counters of a car with a missing node
        self.dt = 1.0 / sc.rates.control_hz
        self.status_div = max(1, int(round(sc.rates.control_hz / STATUS_HZ)))
        self.hb_div = max(1, int(round(sc.rates.control_hz / HEARTBEAT_HZ)))
        self.k = 0
        self.seq = 0
        self.off_clock_commands = 0   # real time: commands whose receive time was not on the wall clock
        self.warm_up(cars[0])

    def warm_up(self, car: CarTruth) -> None:
        """Load the compiled physics before the first real step (a throw-away copy of the fleet)."""
        spare = Plant([car], np.zeros(1), 0, False, self.sc.rates.plant_hz, self.sc.rates.control_hz)
        spare.sample()
        spare.advance(np.zeros(1), np.zeros(1))

    @property
    def t_s(self) -> float:
        return self.k * self.dt

    def send_sensors(self) -> None:
        """Sample every car now and send its IMU and encoder frames; publish ground truth."""
        raw = self.bench.sample() if self.bench is not None else self.plant.sample()
        if self._stuck is None:
            self._stuck = raw.enc_counts.copy()
        raw = faulty_sensors(raw, self.faults, self._stuck)
        for node, f, (imu, enc) in zip(self.nodes, self.faults, sensor_samples(self.nodes, raw)):
            if not f.missing:
                self.io.send_sensors(node, imu, enc)
            else:
                self._send_some(node, f, imu, enc)
        if self.publish is not None:
            self.publish(self.t_s, self.plant.truth())

    def _send_some(self, node: int, f: CarFaults, imu: Any, enc: Any) -> None:
        """A car with a missing node: the frames of the nodes that are there."""
        from hal import codec

        for role, msg, enc_fn in (("imu", imu, codec.encode_imu), ("encoders", enc, codec.encode_encoders)):
            if role not in f.missing:
                c = self._counters.get((node, role), 0)
                self.io.bus.send(enc_fn(msg, c))
                self._counters[(node, role)] = (c + 1) & 0xF

    def take_commands(self, cmds: list, t_s: float | None = None) -> None:
        """Hand valid commands to their cars' drivers, as received at ``t_s`` (default: this step's time) [s]."""
        t = self.t_s if t_s is None else t_s
        for c in cmds:
            i = self.node_index.get(c.node_id)
            if i is not None:
                self.drivers[i].command(c, t)

    def housekeeping(self) -> None:
        """Watchdogs, then the drivers' status and every node's heartbeat when due."""
        t = self.t_s
        for d in self.drivers:
            d.tick(t)
        if self.k % self.status_div == 0:
            for d, f in zip(self.drivers, self.faults):
                if "motor_driver" not in f.missing:
                    self.io.send_status(d.status())
        if self.k % self.hb_div == 0:
            up = int(t * 1000)
            for d, f in zip(self.drivers, self.faults):
                for role, name, state in ((NodeRole.MOTOR_DRIVER, "motor_driver", int(d.state)),
                                          (NodeRole.IMU, "imu", int(SensorNodeState.OK)),
                                          (NodeRole.ENCODERS, "encoders", int(SensorNodeState.OK))):
                    if name not in f.missing:
                        self.io.send_heartbeat(d.node_id, role, state, up)
        every = max(1, int(round(BUS_OFF_EVERY_S / self.dt)))
        if self.k % every == 0 and any(f.bus_off for f in self.faults):
            # what a controller's driver reports on every socket of the bus (hal/errorframes.py)
            self.io.bus.send(error_frame(CAN_ERR_BUSOFF | CAN_ERR_CNT, bytes(6) + bytes([255, 0])))

    def advance(self) -> None:
        """Lockstep: integrate one control period with the torques the drivers hold."""
        self.housekeeping()
        tl, tr = applied_torques(self.drivers, self.faults)
        if self.bench is not None:
            self.bench.advance(tl, tr, self.dt)
        else:
            self.plant.advance(tl, tr)
        self.k += 1

    def advance_received(self, t0_s: float, substep_s: float, commands: list[tuple[Any, float]],
                         now_s: float) -> None:
        """Real time: integrate the period that began at ``t0_s``, each command from the first substep
        after it was received.

        A motor driver applies a command when it receives it, not at the next control period, so a
        command that arrives a little late costs a little, not a whole period. The plant need not be
        awake for that: the frames' receive times say which substep each command acts from, and the
        substeps before it are integrated with the torques held before it. Nothing samples the physics
        inside a period, so the trajectory is the same as applying each command on arrival.

        Parameters
        ----------
        t0_s : float
            The period's start on the frames' receive clock [s].
        substep_s : float
            One physics substep on that clock [s] (the scenario's, divided by ``--speed``).
        commands : list of (MotorCommand, float)
            Commands with their receive times [s] (:meth:`hal.car_io.PlantBusIO.queued_commands`).
            One received after the period acts from the next, and so does one whose receive time lies
            before the previous period or after ``now_s`` (an interface that stamps frames on a clock of
            its own; counted in :attr:`off_clock_commands`).
        now_s : float
            When the commands were taken from the bus, on the same clock [s].
        """
        self.housekeeping()
        p = self.plant
        done = 0
        for cmd, rx_s in commands:
            # received during substep j-1: acts from substep j, as the driver's next tick
            into = (rx_s - t0_s) / substep_s
            if not -p.nsub <= into or rx_s > now_s + 1e-3:   # not this clock (an interface's own): next period
                self.off_clock_commands += 1
                into = p.nsub
            acts = min(p.nsub, max(0, math.ceil(into)))
            self._integrate(done, acts)
            done = max(done, acts)
            self.take_commands([cmd], self.t_s + acts * p.dt_plant)
        self._integrate(done, p.nsub)
        p.steps += 1
        self.k += 1

    def _integrate(self, start: int, stop: int) -> None:
        """Substeps ``start`` up to ``stop`` of this period with the torques the drivers hold now."""
        if stop > start:
            p = self.plant
            tl, tr = applied_torques(self.drivers, self.faults)
            if self.bench is not None:
                self.bench.advance(tl, tr, (stop - start) * p.dt_plant)
                return
            rk4_advance(p.state, p.fallen, tl, tr, p.pp, p.dt_plant, stop - start)


def wait_for_firmware(io: PlantBusIO, sc: Scenario, timeout_s: float) -> None:
    """Block until every car's firmware heartbeat has been seen.

    Raises
    ------
    LockstepTimeout
        Naming the cars that never said hello.
    """
    end = time.monotonic() + timeout_s
    want = {r.node_id: r.id for r in sc.robots}
    while time.monotonic() < end:
        io.recv_commands(0.05, until_all=False)
        if all(n in io.firmware_heartbeats for n in want):
            return
    missing = [rid for n, rid in want.items() if n not in io.firmware_heartbeats]
    raise LockstepTimeout(f"no firmware heartbeat from car(s) {', '.join(missing)} within {timeout_s:g} s")


def run_lockstep(nodes: PlantNodes, steps: int, timeout_s: float, stop: list[bool]) -> None:
    """One step per complete set of motor commands, with one step in flight.

    A command computed from the sensors of step k acts from period k+1 on, so period k integrates
    with the commands of step k-1. The plant therefore sends the sensors of step k, then waits for
    the commands of step k-1 (not k), then integrates period k: while it waits and integrates, the
    firmware computes step k. The trajectory is the same as stepping one at a time; a firmware is
    never more than one command ahead, and that command waits in :meth:`PlantBusIO.next_commands`.
    """
    def take_previous() -> None:
        cmds, missing = nodes.io.next_commands(timeout_s)
        if missing:
            names = ", ".join(nodes.ids[nodes.node_index[n]] for n in missing)
            raise LockstepTimeout(f"lockstep: no motor command from car(s) {names} within {timeout_s:g} s "
                                  f"at t = {nodes.t_s - nodes.dt:.3f} s (firmware dead or stalled)")
        nodes.take_commands(cmds)

    for k in range(steps):
        if stop[0]:
            return
        nodes.send_sensors()
        if k:
            take_previous()       # step k-1's: they act over period k
        nodes.advance()
    if steps and not stop[0]:
        take_previous()           # the last step's, so every firmware's last send is taken


def run_realtime(nodes: PlantNodes, steps: int, speed: float, stop: list[bool]) -> dict[str, float]:
    """Step on absolute deadlines, waking once a period.

    At each deadline the plant integrates the period that just ended with the commands received in it
    (:meth:`PlantNodes.advance_received`), then samples and sends the sensors. Waking once a period,
    not once a physics substep, it takes a fifth of the wake-ups, and it runs only at the period's
    start: the firmwares' cycles come later in the period, and the plant (above them under SCHED_FIFO)
    no longer preempts them.
    """
    period = nodes.dt / speed
    substep = period / nodes.plant.nsub
    t0 = time.monotonic()
    late = 0
    t_start_s = 0.0                       # the current period's start on the frames' clock
    for k in range(steps + 1):
        if stop[0]:
            break
        deadline = t0 + k * period
        delay = deadline - time.monotonic()
        if delay > 0:
            time.sleep(delay)
        elif delay < -period:
            late += 1
        # the frames' receive clock (epoch based) at this deadline
        at_deadline_s = time.time() - (time.monotonic() - deadline)
        if k == 0:
            nodes.take_commands([c for c, _ in nodes.io.queued_commands()])
        else:
            nodes.advance_received(t_start_s, substep, nodes.io.queued_commands(), time.time())
        if k == steps:
            break
        t_start_s = at_deadline_s
        nodes.send_sensors()
    return {"late_steps": late}


#: Control periods of ground truth in one Zenoh message (20 ms at 200 Hz; one a step cost ~0.1 ms of CPU
#: a step across the processes, most of it per message).
TRUTH_BATCH_STEPS = 4


class TruthPublisher:
    """The plant's ground truth on Zenoh: every step, sent as a :class:`comms.messages.PlantTruthBatch`
    every :data:`TRUTH_BATCH_STEPS` steps from a :class:`comms.pubthread.QueuedPublisher` (off the plant's
    loop). Each step keeps the wall-clock time it was sampled at, which the recorder logs it at.
    :meth:`close` sends what is left first.
    """

    def __init__(self, sc: Scenario, args: argparse.Namespace) -> None:
        from comms import messages as m
        from comms.pubthread import QueuedPublisher
        from comms.session import ZenohConfig, wait_for_token

        self._m = m
        from comms import security  # TLS + ACL; the plant's truth only feeds the log, so it is not signed

        zcfg = ZenohConfig.from_dict(sc.zenoh, listen=args.zenoh_listen, connect=args.zenoh_connect)
        sec = security.for_process(args, sc, "plant", [], signs=False, who="plant")
        self.pub = QueuedPublisher(sec.apply(zcfg) if sec else zcfg)
        for peer in args.wait_peer or []:
            wait_for_token(self.pub.session, m.alive_key(sc.fleet, peer), args.ready_timeout)
        self.session = self.pub.session
        self.ids = sc.robot_ids
        self.key = m.plant_key(sc.fleet)
        self.seq = 0
        self._steps: list = []
        self._sampled: list[float] = []

    def __call__(self, t_s: float, truth: dict[str, np.ndarray]) -> None:
        """Take one step's ground truth (``Plant.truth()``) at simulated time ``t_s`` [s]."""
        m = self._m
        cols = [truth[k].tolist() for k in m.TRUTH_FIELDS]
        fallen = truth["fallen"].tolist()
        cars = tuple(m.CarTruth(rid, *(c[i] for c in cols), fallen=bool(fallen[i])) for i, rid in enumerate(self.ids))
        self._steps.append(m.PlantTruth(t_s, self.seq, cars))
        self._sampled.append(time.time())
        self.seq += 1
        if len(self._steps) >= TRUTH_BATCH_STEPS:
            self.flush()

    def flush(self) -> None:
        """Send the steps taken since the last batch (none: nothing)."""
        if self._steps:
            m = self._m
            self.pub.put(self.key, m.encode_plant_truth_batch(m.PlantTruthBatch(time.time(), tuple(self._steps),
                                                                                  tuple(self._sampled))))
            self._steps, self._sampled = [], []

    def close(self) -> None:
        """Send what is left, then close the publisher (it sends what it has queued)."""
        try:
            self.flush()
        finally:
            self.pub.close()


def make_truth_publisher(sc: Scenario, args: argparse.Namespace) -> tuple[Any, Any]:
    """The ground-truth publisher (called once a step) and the object to close, or (None, None) without Zenoh."""
    if args.no_zenoh:
        return None, None
    pub = TruthPublisher(sc, args)
    return pub, pub


def main(args: argparse.Namespace) -> int:
    fleet = load_fleet(args.scenario)       # a scenario, or one naming a fleet file (fleet_file:)
    sc = fleet.scenario.with_overrides(args.duration, args.seed)
    faults = parse_fault_block(fleet.plant_faults, args.scenario, sc.robot_ids)
    faults.update(parse_fault_args(args.fault, sc.robot_ids))
    stop = [False]

    def on_signal(signum: int, _frame: Any) -> None:
        stop[0] = True

    signal.signal(signal.SIGTERM, on_signal)
    signal.signal(signal.SIGINT, on_signal)
    from base.realtime import freeze_heap, normal_scheduling, pin_cpus, set_realtime_priority

    publish, pub = make_truth_publisher(sc, args)
    bus = open_bus(CanConfig.resolve(sc.can or None, sc.source, args.bus))
    token = None
    try:
        io = PlantBusIO(bus, [r.node_id for r in sc.robots])
        io.filter_own_nodes()
        nodes = PlantNodes(sc, io, publish, faults, args.bench)
        freeze_heap()
        # real-time scheduling only now, for every thread: the start-up must not run under SCHED_FIFO
        # beside other real-time loops (base/realtime.py)
        sched = set_realtime_priority(args.rt_priority, args.nice, args.slice_us * 1e-6, args.batch) + pin_cpus(args.cpus)
        print(f"plant: {len(sc.robots)} car(s), bus {bus.interface}:{bus.channel} ({bus.reason}), "
              f"{'lockstep' if args.lockstep else f'real time x{args.speed:g}'}, {sched}", file=sys.stderr, flush=True)
        if not args.no_wait:
            wait_for_firmware(io, sc, args.ready_timeout)
        if pub is not None:
            # "the plant's clock starts now": a real-time remote waits for this token to start its script
            from comms import messages as m

            token = pub.session.liveliness().declare_token(m.alive_key(sc.fleet, PLANT_TOKEN))
        steps = int(round(sc.duration_s * sc.rates.control_hz))
        if args.lockstep:
            run_lockstep(nodes, steps, args.lockstep_timeout, stop)
        else:
            run_realtime(nodes, steps, args.speed, stop)
        trips = {nodes.ids[i]: d.trips for i, d in enumerate(nodes.drivers) if d.trips}
        fallen = [nodes.ids[i] for i, f in enumerate(nodes.plant.fallen) if f]
        rejected = io.rejected | {"malformed": bus.health().rx_malformed}
        print(f"plant: done at t = {nodes.t_s:.3f} s; rejected frames {rejected}; watchdog trips {trips or 'none'}; "
              f"fallen {fallen or 'none'}", file=sys.stderr, flush=True)
        if nodes.off_clock_commands:
            print(f"plant: {nodes.off_clock_commands} motor command(s) had receive times off the wall clock "
                  "(the CAN interface stamps frames on a clock of its own?); they acted from the period after the "
                  "one they came in", file=sys.stderr)
        if any(d.state == DriverState.WATCHDOG_TRIPPED for d in nodes.drivers):
            print("plant: a motor driver watchdog tripped (see status)", file=sys.stderr)
    finally:
        normal_scheduling()   # the teardown from here on must not hold a CPU from other real-time loops
        bus.close()
        if token is not None:
            try:
                token.undeclare()
            except Exception:  # noqa: BLE001 - the session may be gone
                pass
        if pub is not None:
            pub.close()
    return 0
