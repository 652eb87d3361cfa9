"""A real car's faults, emulated by the plant (``dualbeacon plant --fault ROBOT:KIND[=VALUE]``).

Each is what a builder meets on a first bring-up, so ``dualbeacon car check``, ``calibrate-imu``,
``test-motors`` and ``calibrate-odometry`` can be tested against it in SITL:

========================  =====================================================================
kind                      what the plant does
========================  =====================================================================
``missing_node=ROLE``     that node (``imu``, ``encoders``, ``motor_driver``) sends nothing
``reversed_motor=SIDE``   that motor (``left``/``right``) turns the wrong way for its command
``reversed_encoder=SIDE`` that encoder counts the wrong way
``stuck_encoder=SIDE``    that encoder's count never changes
``gyro_bias=RAD_S``       the pitch gyro reads this much more [rad/s] (on top of the truth's)
``mount_pitch=RAD``       the IMU is mounted pitched by this [rad]: it reads the car's pitch plus it
``radius_left=SCALE``     the left wheel's rolling radius is the nominal times this (odometry only)
``radius_right=SCALE``    the same for the right wheel
``ignore_watchdog``       the motor driver keeps the last torque when commands stop
``bus_off``               the bus reports bus-off (an error frame) once a second
========================  =====================================================================
"""
from __future__ import annotations

import math
from dataclasses import dataclass, replace
from typing import Any, Iterable, Mapping

from base.errors import ConfigError

ROLES = ("imu", "encoders", "motor_driver")
SIDES = ("left", "right")
KINDS = ("missing_node", "reversed_motor", "reversed_encoder", "stuck_encoder", "gyro_bias", "mount_pitch",
         "radius_left", "radius_right", "ignore_watchdog", "bus_off")


@dataclass(frozen=True)
class CarFaults:
    """One car's emulated faults (none by default)."""

    missing: frozenset[str] = frozenset()
    reversed_motor: frozenset[str] = frozenset()
    reversed_encoder: frozenset[str] = frozenset()
    stuck_encoder: frozenset[str] = frozenset()
    gyro_bias_rad_s: float = 0.0
    mount_pitch_rad: float = 0.0
    radius_scale: tuple[float, float] = (1.0, 1.0)
    ignore_watchdog: bool = False
    bus_off: bool = False

    def motor_sign(self, side: int) -> float:
        """+1, or -1 for a reversed motor on ``side`` (0 left, 1 right)."""
        return -1.0 if SIDES[side] in self.reversed_motor else 1.0

    def encoder_sign(self, side: int) -> int:
        return -1 if SIDES[side] in self.reversed_encoder else 1


def _set(f: CarFaults, kind: str, value: Any, source: str, where: str) -> CarFaults:
    def pick(allowed: tuple[str, ...]) -> str:
        if value not in allowed:
            raise ConfigError(source, where, f"one of {', '.join(allowed)}", value)
        return str(value)

    def number(lo: float, hi: float) -> float:
        try:
            x = float(value)
        except (TypeError, ValueError):
            raise ConfigError(source, where, f"a number from {lo:g} to {hi:g}", value) from None
        if not (math.isfinite(x) and lo <= x <= hi):
            raise ConfigError(source, where, f"a number from {lo:g} to {hi:g}", value)
        return x

    if kind == "missing_node":
        return replace(f, missing=f.missing | {pick(ROLES)})
    if kind in ("reversed_motor", "reversed_encoder", "stuck_encoder"):
        return replace(f, **{kind: getattr(f, kind) | {pick(SIDES)}})
    if kind == "gyro_bias":
        return replace(f, gyro_bias_rad_s=number(-1.0, 1.0))
    if kind == "mount_pitch":
        return replace(f, mount_pitch_rad=number(-0.5, 0.5))
    if kind in ("radius_left", "radius_right"):
        s = list(f.radius_scale)
        s[0 if kind == "radius_left" else 1] = number(0.5, 2.0)
        return replace(f, radius_scale=(s[0], s[1]))
    if kind in ("ignore_watchdog", "bus_off"):
        if value not in (None, True):
            raise ConfigError(source, where, "no value (a flag)", value)
        return replace(f, **{kind: True})
    raise ConfigError(source, where, f"a fault kind: one of {', '.join(KINDS)}", kind)


def parse_fault_args(args: Iterable[str], robot_ids: list[str]) -> dict[str, CarFaults]:
    """``--fault ROBOT:KIND[=VALUE]`` options, as each robot's faults.

    Raises
    ------
    ConfigError
        Naming the option and what was expected.
    """
    out: dict[str, CarFaults] = {}
    for a in args:
        robot, sep, spec = a.partition(":")
        if not sep or robot not in robot_ids:
            raise ConfigError("--fault", a, f"ROBOT:KIND[=VALUE] with ROBOT one of {', '.join(robot_ids)}", a)
        kind, eq, value = spec.partition("=")
        out[robot] = _set(out.get(robot, CarFaults()), kind, value if eq else None, "--fault", a)
    return out


def parse_fault_block(doc: Mapping[str, Any] | None, source: str, robot_ids: list[str]) -> dict[str, CarFaults]:
    """A scenario's ``plant_faults: {A: {reversed_motor: left, gyro_bias: 0.02, bus_off: true}}``.

    Raises
    ------
    ConfigError
        Naming the file and the field (``plant_faults.A.gyro_bias``).
    """
    out: dict[str, CarFaults] = {}
    if doc is None:
        return out
    if not isinstance(doc, Mapping):
        raise ConfigError(source, "plant_faults", "a mapping of robot id to its faults", doc)
    for robot, kinds in doc.items():
        if robot not in robot_ids:
            raise ConfigError(source, f"plant_faults.{robot}", f"a robot id: one of {', '.join(robot_ids)}", robot)
        if not isinstance(kinds, Mapping):
            raise ConfigError(source, f"plant_faults.{robot}", "a mapping of fault kind to value", kinds)
        f = CarFaults()
        for kind, value in kinds.items():
            where = f"plant_faults.{robot}.{kind}"
            for v in (value if isinstance(value, list) else [value]):
                f = _set(f, kind, v, source, where)
        out[robot] = f
    return out


def faults_for(robot_ids: list[str], faults: Mapping[str, CarFaults]) -> list[CarFaults]:
    """Each robot's faults in robot order (none for one not named)."""
    return [faults.get(r, CarFaults()) for r in robot_ids]



