"""``dualbeacon firmware --scenario S --robot A``: one car's firmware process (the shell).

Each cycle: sensors from the HAL, then the pure control core, then the motor
command; beacons and telemetry are queued for the Zenoh thread. Two schedulers:

- **timer** (default): absolute deadlines at the control period (``--speed``
  scales them). A cycle that overruns is counted and the missed cycles are
  skipped, never burst through to catch up.
- **lockstep** (``--lockstep``): one step per sensor set from the plant. Step k
  uses its neighbours' beacons of step k-1 (sequence number k // beacon_div),
  waited for with a bound, so runs are deterministic.

The pieces: :mod:`firmware_py.shell` (``CarShell``: one cycle), :mod:`firmware_py.inputs` (a
cycle's readings packed for the core, pure), :mod:`firmware_py.loops` (the two schedulers and the
start-up), :mod:`firmware_py.deadline` and :mod:`firmware_py.sensor_stream` (the timer's deadlines and
sensor sets), :mod:`firmware_py.link_port` (what the shell needs of its beacon link). This module
is the command: its options and ``main``; ``python -m firmware_py`` runs it without the dualbeacon CLI.

Safety: the core's state machine (STANDBY, BALANCING, FAULT) cuts torque on pitch
beyond the limit, on sensor frames missing for 3 periods, on bus-off and on a
motor-driver fault; FAULT needs an explicit re-arm (``--arm`` at start, then
SIGUSR1). On SIGINT/SIGTERM the firmware sends a disable command and exits.
"""
from __future__ import annotations

import argparse
import pathlib
import signal
import sys
import time
from typing import Any, Callable

from base.config import Scenario
from base.fleet import load_fleet
from base.errors import BusOffError, ConfigError
from base.procargs import add_process_arguments
from base.realtime import freeze_heap, lock_memory, normal_scheduling, pin_cpus, set_realtime_priority
from comms import security
from firmware_py.deadline import SPIN_S
from firmware_py.link_port import LockstepLink, RealTimeLink
from firmware_py.loops import SENSOR_PHASE_S, run_lockstep, run_timer, start_up
from firmware_py.safety import Mode, describe_causes
from firmware_py.sdnotify import Notifier
from firmware_py.shell import CarShell
from hal.bus import CanConfig, open_bus
from hal.car_io import CarIO

__all__ = ["CarShell", "add_arguments", "main", "open_link", "run_lockstep", "run_timer", "start_up"]

TIMER_GRACE_S = 2.0      # timer mode: run this long past --duration (the plant, not the firmware, ends a run)


def add_arguments(p: argparse.ArgumentParser) -> None:
    add_process_arguments(p, lockstep_timeout_s=5.0)
    security.add_arguments(p)   # --keys DIR | --insecure
    p.add_argument("--robot", required=True, help="this car's id in the scenario")
    p.add_argument("--mlock", action="store_true", help="lock the process's memory (mlockall) before the loop")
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


def open_link(sc: Scenario, robot_id: str, args: argparse.Namespace,
              clock: Callable[[], float]) -> LockstepLink | RealTimeLink | None:
    """The car's Zenoh beacon link (None with ``--no-zenoh``); ``clock`` ages its beacons, s."""
    if args.no_zenoh:
        return None
    from comms.impair import receiver_hook
    from comms.link import BeaconLink
    from comms.session import ZenohConfig

    cfg = ZenohConfig.from_dict(sc.zenoh, listen=args.zenoh_listen, connect=args.zenoh_connect)
    # every key file is checked here, before the car can arm
    hears, ref_to = sc.topology.hears(sc.robot_ids), sc.topology.reference_to
    trusts = [f"car-{h}" for h in hears[robot_id]] + ["remote"]   # the remote's commands reach every car
    sec = security.for_process(args, sc, f"car-{robot_id}", trusts, who=f"firmware {robot_id}")
    cfg = sec.apply(cfg) if sec is not None else cfg
    # real time: the network conditions impair the beacons this link receives (lockstep: the shell decides)
    impair = None if args.lockstep else receiver_hook(sc, robot_id)
    return BeaconLink(cfg, sc.fleet, robot_id, hears[robot_id], robot_id in ref_to,
                      beacon_period_s=1.0 / sc.rates.beacon_hz, clock=clock,
                      guard=sec.guard if sec is not None else None, impair=impair)


def main(args: argparse.Namespace) -> int:
    fleet = load_fleet(args.scenario)       # a scenario, a fleet file, or a scenario naming one
    sc = fleet.scenario.with_overrides(args.duration, args.seed)
    if args.robot not in sc.robot_ids:
        raise ConfigError(sc.source, "robots", f"a robot with id {args.robot!r}", sc.robot_ids)
    own = fleet.car(args.robot).zenoh          # a fleet file's real addresses; the command line wins
    args.zenoh_listen = args.zenoh_listen or own.get("listen") or None
    args.zenoh_connect = args.zenoh_connect or own.get("connect") or None
    period_ms = 1e3 / sc.rates.control_hz
    if not 0.0 <= args.sensor_phase_ms <= 0.8 * period_ms:
        raise ConfigError("command line", "--sensor-phase-ms", f"0 to {0.8 * period_ms:g} ms (80 % of the "
                          f"{period_ms:g} ms control period)", args.sensor_phase_ms)
    if not 0.0 <= args.spin_us <= 1000.0:
        raise ConfigError("command line", "--spin-us", "0 to 1000 us", args.spin_us)
    stop = [False]
    bus = open_bus(CanConfig.resolve(fleet.car(args.robot).can or None, sc.source, args.bus))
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
    shell = CarShell(sc, args.robot, io, link, args.lockstep, args.lockstep_timeout,
                     fleet.car(args.robot).calibration)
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
    if args.mlock:
        sched += f", {lock_memory()}"
    print(f"firmware {args.robot}: node {shell.node_id}, bus {bus.interface}:{bus.channel} ({bus.reason}; node filter "
          f"{'in the kernel' if bus.kernel_filtered else 'in the HAL'}), hears "
          f"{shell.hears or 'no one'}{' + reference' if shell.hears_ref else ''}, "
          f"{'lockstep' if args.lockstep else 'timer'}, {sched}", file=sys.stderr, flush=True)
    print(f"firmware {args.robot}: code in {pathlib.Path(__file__).parent}, python {sys.executable}",
          file=sys.stderr, flush=True)
    code = 0
    plant_ended = False
    notifier = shell.notifier = Notifier()   # systemd's Type=notify (does nothing without NOTIFY_SOCKET)
    try:
        first = start_up(shell, link, args.ready_timeout, set(args.wait_peer or []), stop)
        notifier.ready(f"{args.robot}: control loop running")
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
        notifier.stopping(f"{args.robot}: stopping")
        normal_scheduling()   # the teardown from here on must not hold a CPU from other real-time loops
        mode = Mode(int(shell.state.mode[0])).name
        if mode == "FAULT" and shell.out is not None:
            mode += f" (cause: {describe_causes(int(shell.out.cause[0]))})"
        counters = link.counters() if link is not None else {}
        why = "; the plant ended the run" if plant_ended else ""
        print(f"firmware {args.robot}: stopped at step {shell.k} in {mode}{why}; overruns {shell.overruns}; "
              f"rejected CAN "
              f"{ {k: v for k, v in (io.rejected | {'malformed': bus.health().rx_malformed}).items() if v} or 'none'}; "
              f"unpaired sensor samples "
              f"{io.unpaired_samples}; beacons "
              f"{ {k: v for k, v in counters.get('rejected', {}).items() if v} or 'none rejected'}; references "
              f"{ {k: v for k, v in counters.get('reference_rejected', {}).items() if v} or 'none rejected'}"
              + (f"; network: {counters['impaired_lost']} of {counters['accepted']} accepted beacons lost, "
                 f"{counters['impaired_late']} late; lost by sender "
                 f"{ {r: f'{v[1]}/{v[0]}' for r, v in counters['impaired_by'].items()} }"
                 if link is not None and getattr(link, "impair", None) else ""),
              file=sys.stderr, flush=True)
        if link is not None:
            link.close()
        bus.close()
    return code
