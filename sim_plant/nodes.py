"""Emulated CAN nodes of each car: the motor driver (with its watchdog), IMU and encoders.

The motor driver behaves like ODrive's axis watchdog: with no valid motor command
for ``watchdog_s`` (50 ms) it drops torque to zero, reports WATCHDOG_TRIPPED with
the WATCHDOG fault bit in its status, and stays tripped until the firmware sends a
command with ``enable = 0`` (an explicit re-arm) followed by ``enable = 1``.
Time is passed in (the wall clock in real-time mode, simulated time in lockstep).
"""
from __future__ import annotations

from dataclasses import dataclass, field

import numpy as np

from hal.frames import DriverState, EncoderSample, FaultFlags, ImuSample, MotorCommand, MotorStatus
from sim_plant.car_faults import CarFaults
from sim_plant.plant import RawSensors

WATCHDOG_S = 0.050


@dataclass
class MotorDriver:
    """One car's emulated motor driver.

    Attributes
    ----------
    node_id : int
    state : DriverState
    faults : FaultFlags
    torque_left_nm, torque_right_nm : float
        The torque it applies now [N m].
    last_rx_s : float or None
        Time of the last valid command [s].
    trips : int
        How often the watchdog fired.
    """

    node_id: int
    watchdog_s: float = WATCHDOG_S
    state: DriverState = DriverState.IDLE
    faults: FaultFlags = FaultFlags.NONE
    torque_left_nm: float = 0.0
    torque_right_nm: float = 0.0
    last_rx_s: float | None = None
    trips: int = 0
    ignore_watchdog: bool = False   # an emulated fault: a driver that never trips
    _need_disable: bool = field(default=False, repr=False)

    def command(self, cmd: MotorCommand, now_s: float) -> None:
        """Take a valid (E2E-checked) command received at ``now_s``."""
        self.last_rx_s = now_s
        if self.state == DriverState.WATCHDOG_TRIPPED:
            if not cmd.enable:
                self.state, self.faults, self._need_disable = DriverState.IDLE, FaultFlags.NONE, False
            return
        if cmd.enable:
            self.state = DriverState.ARMED
            self.torque_left_nm, self.torque_right_nm = cmd.torque_left_nm, cmd.torque_right_nm
        else:
            self.state = DriverState.IDLE
            self.torque_left_nm = self.torque_right_nm = 0.0

    def tick(self, now_s: float) -> None:
        """Run the watchdog at ``now_s``."""
        if self.ignore_watchdog:
            return
        if self.state == DriverState.ARMED and (self.last_rx_s is None or now_s - self.last_rx_s > self.watchdog_s):
            self.state = DriverState.WATCHDOG_TRIPPED
            self.faults |= FaultFlags.WATCHDOG
            self.torque_left_nm = self.torque_right_nm = 0.0
            self.trips += 1

    def status(self) -> MotorStatus:
        return MotorStatus(self.node_id, self.state, self.faults, self.torque_left_nm, self.torque_right_nm)


def sensor_samples(node_ids: list[int], raw: RawSensors) -> list[tuple[ImuSample, EncoderSample]]:
    """The IMU and encoder samples of every car, in robot order."""
    gp, gy = raw.gyro_pitch_rad_s.tolist(), raw.gyro_yaw_rad_s.tolist()
    ax, az = raw.accel_x_m_s2.tolist(), raw.accel_z_m_s2.tolist()
    enc = raw.enc_counts.tolist()
    return [(ImuSample(n, gp[i], gy[i], ax[i], az[i]), EncoderSample(n, int(enc[i][0]), int(enc[i][1])))
            for i, n in enumerate(node_ids)]


def applied_torques(drivers: list[MotorDriver], faults: list[CarFaults] | None = None
                    ) -> tuple[np.ndarray, np.ndarray]:
    """(left, right) torque every driver applies now [N m] (a reversed motor's negated)."""
    left = np.array([d.torque_left_nm for d in drivers])
    right = np.array([d.torque_right_nm for d in drivers])
    for i, f in enumerate(faults or ()):
        left[i] *= f.motor_sign(0)
        right[i] *= f.motor_sign(1)
    return left, right


def faulty_sensors(raw: RawSensors, faults: list[CarFaults], stuck: np.ndarray) -> RawSensors:
    """The physics' readings as a faulty car's sensors give them (see :mod:`sim_plant.car_faults`).

    ``stuck`` (N, 2) holds each encoder's count at its first reading; a stuck encoder keeps it.
    A wheel-radius scale s divides its counts by s (the wheel turns 1/s as far for the same travel).
    """
    if not any(f != CarFaults() for f in faults):
        return raw
    gp, gy, ax, az = (a.copy() for a in (raw.gyro_pitch_rad_s, raw.gyro_yaw_rad_s, raw.accel_x_m_s2,
                                          raw.accel_z_m_s2))
    enc = raw.enc_counts.copy()
    for i, f in enumerate(faults):
        gp[i] += f.gyro_bias_rad_s
        if f.mount_pitch_rad:
            c, s = np.cos(f.mount_pitch_rad), np.sin(f.mount_pitch_rad)
            ax[i], az[i] = ax[i] * c - az[i] * s, az[i] * c + ax[i] * s
        for side, name in enumerate(("left", "right")):
            counts = int(np.floor(enc[i, side] / f.radius_scale[side])) * f.encoder_sign(side)
            enc[i, side] = stuck[i, side] if name in f.stuck_encoder else counts
    return RawSensors(gp, gy, ax, az, enc)
