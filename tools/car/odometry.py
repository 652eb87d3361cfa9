"""``dualbeacon car calibrate-odometry``: each wheel's counts per metre over a measured distance.

The car stands upright at a first mark, is rolled (pushed, or driven slowly) straight to a second
mark a measured distance ahead, and each encoder's counts over that distance give its counts per
metre, hence its rolling radius (r = counts_per_rev / (2 pi counts_per_m)). An encoder counts the
wheel's turn relative to the body, so a pitch that differs between the two marks is added back
from the IMU (less its mounting offset). Left and right radii that differ are mismatched wheels.
"""
from __future__ import annotations

import datetime
import math
from dataclasses import dataclass
from typing import Callable

import numpy as np

from base.car import CarModel
from base.fleet import Calibration
from tools.car.link import CarLink, Refused

#: A radius this far from the nominal means the distance or the encoder setting is wrong.
NOMINAL_TOLERANCE = 0.10
#: Left and right radii further apart than this are mismatched wheels (a warning) ...
MISMATCH_WARN = 0.005
#: ... and this far, refused (a wrong tyre, a flat, a slipping wheel).
MISMATCH_REFUSE = 0.03
HOLD_S = 0.5


@dataclass(frozen=True)
class OdometryCalibration:
    """The result: what :mod:`base.fleet` stores under ``calibration.odometry``.

    Attributes
    ----------
    counts_per_m_left, counts_per_m_right : float
    radius_left_m, radius_right_m : float
    distance_m : float
    mismatch : float
        radius_right / radius_left - 1.
    """

    counts_per_m_left: float
    counts_per_m_right: float
    radius_left_m: float
    radius_right_m: float
    distance_m: float
    mismatch: float

    def as_section(self) -> dict[str, object]:
        return {"counts_per_m_left": round(self.counts_per_m_left, 3),
                "counts_per_m_right": round(self.counts_per_m_right, 3), "distance_m": self.distance_m,
                "date": datetime.datetime.now(datetime.timezone.utc).isoformat(timespec="seconds")}


def _hold(link: CarLink, cal: Calibration) -> tuple[np.ndarray, float]:
    """Counts (left, right) and the body's pitch [rad] at a mark, averaged over a still hold."""
    link.io.poll()
    s = link.read(HOLD_S)
    if len(s) < 10:
        raise Refused("too few sensor sets at the mark: is every node on the bus?")
    if np.ptp(s.enc, axis=0).max() > 2:
        raise Refused("the car rolled while it should stand at the mark: hold it still there")
    pitch = math.atan2(-float(np.mean(s.accel_x_m_s2)), float(np.mean(s.accel_z_m_s2))) - cal.pitch_offset_rad
    return s.enc[-1].astype(float), pitch


def fit_odometry(d_counts: np.ndarray, d_pitch_rad: float, distance_m: float, car: CarModel) -> OdometryCalibration:
    """Counts per metre from the counts over ``distance_m`` [m] and the pitch change between the marks.

    Raises
    ------
    Refused
        An encoder counted down, a radius far from the nominal, or wheels mismatched past 3 %.
    """
    per_rad = car.counts_per_rev / (2.0 * math.pi)
    turned = d_counts + d_pitch_rad * per_rad               # the wheels' turn over the floor
    for side, c in zip(("left", "right"), turned):
        if c <= 0:
            raise Refused(f"the {side} encoder counted {c:.0f} over {distance_m} m forward: it counts the wrong way "
                          "(dualbeacon car test-motors says what to swap)")
    cpm = turned / distance_m
    radius = car.counts_per_rev / (2.0 * math.pi * cpm)
    for side, r in zip(("left", "right"), radius):
        if abs(r / car.wheel_radius_m - 1.0) > NOMINAL_TOLERANCE:
            raise Refused(f"the {side} wheel's radius comes out {r * 1000:.2f} mm, the car file says "
                          f"{car.wheel_radius_m * 1000:.2f} mm: is the distance {distance_m} m right, and "
                          "encoder.counts_per_rev?")
    mismatch = float(radius[1] / radius[0] - 1.0)
    if abs(mismatch) > MISMATCH_REFUSE:
        raise Refused(f"mismatched wheels: left {radius[0] * 1000:.2f} mm, right {radius[1] * 1000:.2f} mm "
                      f"({mismatch * 100:+.1f} %): fit a matching tyre (or a wheel slipped)")
    return OdometryCalibration(float(cpm[0]), float(cpm[1]), float(radius[0]), float(radius[1]), distance_m, mismatch)


def calibrate_odometry(link: CarLink, car: CarModel, cal: Calibration, distance_m: float,
                       ask: Callable[[str], None]) -> OdometryCalibration:
    """The routine: two marks, the user rolls the car between them."""
    ask(f"Stand the car upright at the FIRST mark, still, then press Enter")
    c0, p0 = _hold(link, cal)
    ask(f"Roll it straight to the SECOND mark, {distance_m} m ahead (push it, or drive it slowly), "
        "stop it there upright, then press Enter")
    c1, p1 = _hold(link, cal)
    return fit_odometry(c1 - c0, p1 - p0, distance_m, car)
