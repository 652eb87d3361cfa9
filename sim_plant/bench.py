"""A car on the bench: held upright on a stand with its wheels off the ground, or pushed along the floor.

Bring-up and calibration happen before a car balances, so the plant emulates the bench too
(``dualbeacon plant --bench stand|push``):

- ``stand``: the body is held still and upright; each wheel spins free under its motor's torque,
  against its own inertia and the motor's viscous friction (``dualbeacon car test-motors``,
  ``calibrate-imu``, ``check``).
- ``push``: the body is held upright and pushed along the floor at ``push_m_s`` while
  a push is under way (:meth:`Bench.push`); the wheels roll without slip on their own radii, so a per-wheel radius
  fault shows in the counts (``dualbeacon car calibrate-odometry``).

``wobble_rad`` rocks the held body (a hand that is not still), for the refusals.
The IMU reads gravity in the body frame, with the truth's bias and noise; the car's faults are put
on these readings and torques as on the free plant's (:func:`sim_plant.nodes.faulty_sensors`).
"""
from __future__ import annotations

import math
from typing import Sequence

import numpy as np

from sim_plant.params import CarTruth
from sim_plant.plant import RawSensors

MODES = ("stand", "push")
WOBBLE_HZ = 1.5


class Bench:
    """N cars held on the bench.

    Parameters
    ----------
    cars : sequence of CarTruth
    mode : str
        ``stand`` or ``push``.
    seed : int
        Seeds the sensor noise and the gyro biases (as :class:`sim_plant.plant.Plant` does).
    noise : bool
    """

    def __init__(self, cars: Sequence[CarTruth], mode: str, seed: int, noise: bool) -> None:
        if mode not in MODES:
            raise ValueError(f"bench mode {mode!r}: one of {MODES}")
        self.cars, self.mode, self.noise = tuple(cars), mode, noise
        n = self.n = len(self.cars)
        self.rng = np.random.Generator(np.random.PCG64(seed))
        bias = np.array([[c.gyro_bias_rad_s] for c in self.cars])
        self.gyro_bias = self.rng.uniform(-bias, bias, size=(n, 2)) if noise else np.zeros((n, 2))
        self.wheel_rad = np.zeros((n, 2))        # wheel angle relative to the body [rad]
        self.wheel_rad_s = np.zeros((n, 2))
        self.x_m = np.zeros(n)
        self.t_s = 0.0
        self.push_left_m = np.zeros(n)          # what is left of the push under way [m]
        self.push_m_s = 0.1
        self.wobble_rad = np.zeros(n)
        self._hand: dict[tuple[int, int], list[float]] = {}

    def push(self, car: int, distance_m: float) -> None:
        """A hand pushes car ``car`` forward by ``distance_m`` [m] at :attr:`push_m_s` (push)."""
        self.push_left_m[car] += distance_m

    def hand_turn(self, car: int, side: int, angle_rad: float, duration_s: float) -> None:
        """A hand turns wheel ``side`` (0 left) of car ``car`` by ``angle_rad`` over ``duration_s`` [s] (stand)."""
        self._hand[(car, side)] = [angle_rad / duration_s, duration_s]

    def pitch_rad(self) -> np.ndarray:
        """The held body's true pitch now [rad]."""
        return self.wobble_rad * math.sin(2.0 * math.pi * WOBBLE_HZ * self.t_s)

    def advance(self, torque_left_nm: np.ndarray, torque_right_nm: np.ndarray, dt_s: float) -> None:
        """Hold the torques for ``dt_s`` [s] (a reversed motor turns its wheel the other way)."""
        for i, c in enumerate(self.cars):
            if self.mode == "stand":
                j, b = c.wheel_inertia_kg_m2, c.friction_nm_s_rad
                for side, tau in enumerate((torque_left_nm[i], torque_right_nm[i])):
                    gain = 1.0 + (c.gain_mismatch if side == 1 else 0.0)
                    u = max(-c.torque_max_nm, min(c.torque_max_nm, tau)) * gain
                    w = self.wheel_rad_s[i, side]
                    # the exact step of J w' = u - b w
                    w_new = u / b + (w - u / b) * math.exp(-b * dt_s / j) if b > 0 else w + u / j * dt_s
                    hand = self._hand.get((i, side))
                    if hand is not None:                # the hand holds the wheel to its own speed
                        step = min(dt_s, hand[1])
                        w_new = hand[0]
                        self.wheel_rad[i, side] += hand[0] * step
                        hand[1] -= step
                        if hand[1] <= 0:
                            del self._hand[(i, side)]
                            w_new = 0.0
                        self.wheel_rad_s[i, side] = w_new
                        continue
                    self.wheel_rad[i, side] += 0.5 * (w + w_new) * dt_s
                    self.wheel_rad_s[i, side] = w_new
            else:
                dx = min(self.push_m_s * dt_s, self.push_left_m[i])
                self.push_left_m[i] -= dx
                self.x_m[i] += dx
                r = c.wheel_radius_m       # a radius fault shows in the counts (sim_plant.nodes.faulty_sensors)
                for side in (0, 1):
                    self.wheel_rad_s[i, side] = (dx / dt_s) / r if dt_s > 0 else 0.0
                    self.wheel_rad[i, side] += dx / r
        self.t_s += dt_s

    def sample(self) -> RawSensors:
        """Every car's IMU and encoder reading now, with its faults."""
        n = self.n
        w = self.rng.standard_normal((n, 4)) if self.noise else np.zeros((n, 4))
        pitch = self.pitch_rad()
        rate = self.wobble_rad * 2.0 * math.pi * WOBBLE_HZ * math.cos(2.0 * math.pi * WOBBLE_HZ * self.t_s)
        gp, gy, ax, az = (np.empty(n) for _ in range(4))
        enc = np.empty((n, 2), dtype=np.int64)
        for i, c in enumerate(self.cars):
            g = c.gravity_m_s2
            gp[i] = rate[i] + self.gyro_bias[i, 0] + w[i, 0] * c.gyro_noise_rad_s
            gy[i] = self.gyro_bias[i, 1] + w[i, 1] * c.gyro_noise_rad_s
            ax[i] = -g * math.sin(pitch[i]) + w[i, 2] * c.accel_noise_m_s2
            az[i] = g * math.cos(pitch[i]) + w[i, 3] * c.accel_noise_m_s2
            cprad = c.counts_per_rev / (2.0 * math.pi)
            for side in (0, 1):
                enc[i, side] = int(math.floor((self.wheel_rad[i, side] - pitch[i]) * cprad))
        return RawSensors(gp, gy, ax, az, enc)
