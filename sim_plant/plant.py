"""The simulated fleet: physics state, seeded sensor noise, encoders quantised to counts.

One :class:`Plant` is used by both the in-process simulator and the plant process,
so the two produce the same trajectories for the same scenario and seed.
Per control period: :meth:`Plant.sample` reads the sensors at the current time,
then :meth:`Plant.advance` integrates one control period with the command held.
"""
from __future__ import annotations

from dataclasses import dataclass
from typing import Sequence

import numpy as np

from sim_plant.params import CarTruth
from sim_plant.physics import NSTATE, pack_fleet, rk4_advance, sample_sensors


@dataclass(frozen=True)
class RawSensors:
    """Sensor readings of N cars before the CAN quantisation.

    Attributes
    ----------
    gyro_pitch_rad_s, gyro_yaw_rad_s : ndarray
        (N,) gyro rates with bias and noise.
    accel_x_m_s2, accel_z_m_s2 : ndarray
        (N,) body-frame specific force with noise.
    enc_counts : ndarray
        (N, 2) int64 encoder counts (left, right), not yet wrapped to the wire width.
    """

    gyro_pitch_rad_s: np.ndarray
    gyro_yaw_rad_s: np.ndarray
    accel_x_m_s2: np.ndarray
    accel_z_m_s2: np.ndarray
    enc_counts: np.ndarray


class Plant:
    """N cars on one straight track, each with its own truth.

    Parameters
    ----------
    cars : sequence of CarTruth
        One per car, in robot order.
    x0_m : ndarray
        Start positions (N,) [m]; cars start upright and at rest.
    seed : int
        Seeds every noise source (and the per-car gyro biases).
    noise : bool
        False gives ideal sensors (still quantised).
    plant_hz, control_hz : float
        RK4 rate and the rate at which :meth:`advance` is called.
    """

    def __init__(self, cars: Sequence[CarTruth], x0_m: np.ndarray, seed: int, noise: bool, plant_hz: float,
                 control_hz: float) -> None:
        if len(cars) != len(x0_m):
            raise ValueError(f"{len(cars)} cars for {len(x0_m)} start positions")
        self.cars = tuple(cars)
        self.n = len(x0_m)
        self.pp = pack_fleet(self.cars)
        self.x0_m = np.asarray(x0_m, dtype=float).copy()
        self.state = np.zeros((self.n, NSTATE))
        self.state[:, 0] = self.x0_m
        self.fallen = np.zeros(self.n, dtype=np.bool_)
        self.nsub = int(round(plant_hz / control_hz))
        self.dt_plant = 1.0 / plant_hz
        self.noise = noise
        self.rng = np.random.Generator(np.random.PCG64(seed))
        bias = np.array([[c.gyro_bias_rad_s] for c in self.cars])
        self.gyro_bias = self.rng.uniform(-bias, bias, size=(self.n, 2)) if noise else np.zeros((self.n, 2))
        self._noise_scale = np.array([[c.gyro_noise_rad_s] * 2 + [c.accel_noise_m_s2] * 2 for c in self.cars])
        self._no_noise = np.zeros((self.n, 4))
        self.steps = 0

    @classmethod
    def uniform(cls, car: CarTruth, x0_m: np.ndarray, seed: int, noise: bool, plant_hz: float,
                control_hz: float) -> "Plant":
        """A fleet of identical cars (``car`` for each start position)."""
        return cls([car] * len(x0_m), x0_m, seed, noise, plant_hz, control_hz)

    @property
    def t_s(self) -> float:
        """Simulated time [s]."""
        return self.steps * self.nsub * self.dt_plant

    def sample(self) -> RawSensors:
        """Read every car's IMU and encoders now (one draw of noise per call)."""
        if self.noise:
            w = self.rng.standard_normal((self.n, 4))
            w *= self._noise_scale
        else:
            w = self._no_noise
        imu, enc = np.empty((4, self.n)), np.empty((self.n, 2), dtype=np.int64)
        sample_sensors(self.state, self.fallen, self.pp, self.x0_m, self.gyro_bias, w, imu, enc)
        return RawSensors(imu[0], imu[1], imu[2], imu[3], enc)

    def advance(self, torque_left_nm: np.ndarray, torque_right_nm: np.ndarray) -> None:
        """Integrate one control period with the wheel torque commands held (zero-order hold)."""
        rk4_advance(self.state, self.fallen, np.ascontiguousarray(torque_left_nm, dtype=np.float64),
                    np.ascontiguousarray(torque_right_nm, dtype=np.float64), self.pp, self.dt_plant, self.nsub)
        self.steps += 1

    def truth(self) -> dict[str, np.ndarray]:
        """Ground truth of every car (copies), SI units."""
        s = self.state
        return {"x_m": s[:, 0].copy(), "v_m_s": s[:, 1].copy(), "pitch_rad": s[:, 2].copy(),
                "pitch_rate_rad_s": s[:, 3].copy(), "yaw_rad": s[:, 4].copy(), "yaw_rate_rad_s": s[:, 5].copy(),
                "torque_left_nm": s[:, 6].copy(), "torque_right_nm": s[:, 7].copy(), "fallen": self.fallen.copy()}
