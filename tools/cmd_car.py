"""``dualbeacon car CHECK|CALIBRATION FLEET --robot A``: bring-up of one real car (docs/real-cars.md).

``FLEET`` is a fleet file (``kind: fleet``), a scenario naming one (``fleet_file:``), or a scenario.
The car's firmware must be stopped: these commands talk to its nodes themselves.

- ``check``: one line per check (nodes, E2E, controller, bus load, IMU, encoders, clock, Zenoh
  peers, certificates, latency); exits 1 when any fails.
- ``calibrate-imu``: the car held still and upright; writes ``calibration.imu`` to its car file.
- ``test-motors``: wheels off the ground; each encoder's sign and resolution, each motor's sign,
  the driver's watchdog; says what to swap.
- ``calibrate-odometry``: the car rolled a measured distance; writes ``calibration.odometry``.
- ``install``: the systemd units that run the car's firmware as a service (:mod:`tools.car_install`).
"""
from __future__ import annotations

import argparse
import sys
from typing import Callable

from base.errors import ConfigError
from base.fleet import load_fleet, write_calibration
from tools.car.link import CarLink, Refused, open_car

ACTIONS = ("check", "calibrate-imu", "test-motors", "calibrate-odometry")


def add_arguments(parser: argparse.ArgumentParser) -> None:
    sub = parser.add_subparsers(dest="action", required=True, metavar="ACTION")
    for action, what in zip(ACTIONS, ("one line per check of the car's bus, nodes, sensors, network and machine",
                                      "the gyro bias and the IMU's mounting pitch, the car held still and upright",
                                      "each motor's and encoder's sign and the driver's watchdog, wheels off the ground",
                                      "each wheel's counts per metre, the car rolled between two marks")):
        _add_action_arguments(sub.add_parser(action, help=what))
    from tools import car_install

    car_install.add_arguments(sub.add_parser("install", help="systemd units that run this car's firmware as a service"))


def _add_action_arguments(p: argparse.ArgumentParser) -> None:
    p.add_argument("fleet", help="a fleet file, or a scenario (with or without fleet_file:)")
    p.add_argument("--robot", required=True, help="the car's id in the fleet")
    p.add_argument("--bus", default=None, metavar="INTERFACE[:CHANNEL]", help="override the car's can: block")
    p.add_argument("--yes", action="store_true", help="skip the safety confirmation (tests, scripted bench)")
    p.add_argument("--seconds", type=float, default=5.0, help="calibrate-imu: the hold [s]; check: listening [s]")
    p.add_argument("--distance", type=float, default=None, help="calibrate-odometry: between the marks [m]")
    p.add_argument("--no-hand", action="store_true",
                   help="test-motors: skip the hand turns (the encoders' signs are then assumed right)")
    p.add_argument("--dry-run", action="store_true", help="calibrations: print the result, write nothing")


def _prompt(yes: bool) -> Callable[[str], None]:
    def ask(text: str) -> None:
        print(text, flush=True)
        if not yes:
            input()
    return ask


def run(action: str, fleet_path: str, robot: str, link: CarLink | None = None, ask: Callable[[str], None] | None = None,
        seconds: float = 5.0, distance_m: float | None = None, hand: bool = True, dry_run: bool = False,
        bus_arg: str | None = None, out: Callable[[str], None] = print) -> int:
    """One action on one car; returns the exit code (the library behind the command, for tests).

    Raises
    ------
    ConfigError, Refused, BusError
    """
    fleet = load_fleet(fleet_path)
    entry = fleet.car(robot)
    own = link is None
    link = open_car(fleet, robot, bus_arg) if own else link
    ask = ask or _prompt(False)
    try:
        if action == "check":
            from tools.car.check import run_checks

            lines = run_checks(fleet, link, seconds=min(seconds, 2.0))
            for ln in lines:
                out(str(ln))
            failed = [ln for ln in lines if ln.status == "FAIL"]
            out(f"car {robot}: {len(failed)} check(s) failed" if failed else f"car {robot}: ready")
            return 1 if failed else 0
        if entry.car_file is None and not dry_run:
            raise ConfigError(fleet.source, f"cars[{robot}].car_file",
                              "a car parameter file to store the calibration in (or --dry-run)")
        if action == "calibrate-imu":
            from tools.car.imu import fit_imu

            ask("Hold the car still and upright on its stand, then press Enter")
            cal = fit_imu(link.read(seconds), entry.car.gravity_m_s2)
            out(f"gyro bias {cal.gyro_bias_rad_s:+.5f} rad/s, mounting pitch {cal.pitch_offset_rad:+.5f} rad "
                f"(spread {cal.gyro_std_rad_s:.4f} rad/s, |g| {cal.gravity_m_s2:.3f} m/s^2, {cal.samples} sets)")
            if not dry_run:
                write_calibration(entry.car_file, "imu", cal.as_section())
                out(f"written to {entry.car_file} (calibration.imu)")
            return 0
        if action == "test-motors":
            from tools.car import motors

            ask("The WHEELS MUST BE OFF THE GROUND: the motors will turn. Press Enter to go on (Ctrl-C stops)")
            link.listen(0.3)
            if not link.traffic.status:
                raise Refused(f"car {robot}: no status from its motor driver (node {entry.node_id})")
            lines, signs = motors.hand_turns(link, entry.car, ask) if hand else ([], [1, 1])
            lines += motors.pulses(link, entry.car, signs)
            lines.append(motors.watchdog(link, entry.car))
            for ln in lines:
                out(str(ln))
            return 0 if all(ln.ok for ln in lines) else 1
        if action == "calibrate-odometry":
            from tools.car.odometry import MISMATCH_WARN, calibrate_odometry

            if distance_m is None or not distance_m > 0:
                raise ConfigError("--distance", "--distance", "the measured distance between the marks [m]",
                                  distance_m)
            cal = calibrate_odometry(link, entry.car, entry.calibration, distance_m, ask)
            out(f"counts per metre: left {cal.counts_per_m_left:.1f}, right {cal.counts_per_m_right:.1f}; radius "
                f"left {cal.radius_left_m * 1000:.3f} mm, right {cal.radius_right_m * 1000:.3f} mm (nominal "
                f"{entry.car.wheel_radius_m * 1000:.3f})")
            if abs(cal.mismatch) > MISMATCH_WARN:
                out(f"WARN mismatched wheels: right/left radius {cal.mismatch * 100:+.2f} %; odometry is corrected, "
                    "but the heading hold pulls against it")
            if not dry_run:
                write_calibration(entry.car_file, "odometry", cal.as_section())
                out(f"written to {entry.car_file} (calibration.odometry)")
            return 0
        raise ConfigError("<command line>", "action", f"one of {', '.join(ACTIONS)}", action)
    finally:
        if own:
            link.close()


def main(args: argparse.Namespace) -> int:
    if args.action == "install":
        from tools import car_install

        return car_install.main(args)
    try:
        return run(args.action, args.fleet, args.robot, ask=_prompt(args.yes), seconds=args.seconds,
                   distance_m=args.distance, hand=not args.no_hand, dry_run=args.dry_run, bus_arg=args.bus)
    except Refused as exc:
        print(f"dualbeacon car {args.action}: refused: {exc}", file=sys.stderr)
        return 1
