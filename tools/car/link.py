"""The bench tools' view of one car on its CAN bus: sensor sets, motor commands, the nodes' frames.

``dualbeacon car ...`` talks to a car's nodes directly, without its firmware (stopped for the
bench work): it reads the IMU and encoders, watches the heartbeats and the driver's status, and
sends motor commands itself, through the same :class:`hal.car_io.CarIO` the firmware uses.
"""
from __future__ import annotations

import time
from typing import Callable
from dataclasses import dataclass, field

import numpy as np

from base.errors import DualbeaconError
from base.fleet import CarEntry, Fleet
from hal.bus import CanBus, CanConfig, open_bus
from hal.car_io import CarIO
from hal.frames import Heartbeat, MotorCommand, MotorStatus, NodeRole


class Refused(DualbeaconError):
    """A bench routine that will not go on, and why (the car moves, a node is silent ...)."""


@dataclass
class Samples:
    """Sensor sets read over a while, as arrays (one row a set).

    Attributes
    ----------
    t_s : ndarray
        Receive time of each set, from the first [s].
    gyro_pitch_rad_s, gyro_yaw_rad_s, accel_x_m_s2, accel_z_m_s2 : ndarray
    enc : ndarray
        (n, 2) unwrapped encoder counts (left, right).
    """

    t_s: np.ndarray
    gyro_pitch_rad_s: np.ndarray
    gyro_yaw_rad_s: np.ndarray
    accel_x_m_s2: np.ndarray
    accel_z_m_s2: np.ndarray
    enc: np.ndarray

    def __len__(self) -> int:
        return len(self.t_s)


@dataclass
class Traffic:
    """What a car's nodes said while a routine listened.

    Attributes
    ----------
    heartbeats : dict[NodeRole, list[float]]
        Receive times of each node's heartbeats [s, monotonic].
    status : list of (float, MotorStatus)
        The driver's status frames with their receive times [s, monotonic].
    """

    heartbeats: dict[NodeRole, list[float]] = field(default_factory=dict)
    status: list[tuple[float, MotorStatus]] = field(default_factory=list)


class CarLink:
    """One car's nodes on its bus (open with :func:`open_car`; close it after).

    Parameters
    ----------
    bus : CanBus
    entry : CarEntry
    control_hz : float
        The rate the sensors are sampled and commands are sent at [Hz].
    """

    def __init__(self, bus: CanBus, entry: CarEntry, control_hz: float) -> None:
        self.bus, self.entry = bus, entry
        self.io = CarIO(bus, entry.node_id, sample_period_s=1.0 / control_hz)
        self.io.filter_own_node()
        self.period_s = 1.0 / control_hz
        self.traffic = Traffic()
        self._seen_hb: dict[NodeRole, Heartbeat] = {}
        self._seen_status: MotorStatus | None = None

    def _note(self) -> None:
        """Record the heartbeats and status frames that arrived since the last look."""
        now = time.monotonic()
        for role, hb in self.io.heartbeats.items():
            if self._seen_hb.get(role) is not hb:
                self._seen_hb[role] = hb
                self.traffic.heartbeats.setdefault(role, []).append(now)
        st = self.io.last_status
        if st is not None and st is not self._seen_status:
            self._seen_status = st
            self.traffic.status.append((self.io.last_status_rx_s or now, st))

    def read(self, duration_s: float, command: MotorCommand | None = None,
             on_set: Callable[[int], None] | None = None) -> Samples:
        """Read the sensors for ``duration_s`` [s], sending ``command`` once a set (None: nothing).

        Raises
        ------
        Refused
            No sensor set arrived for half a second (a missing IMU or encoder node).
        BusOffError
            The bus went bus-off.
        """
        rows: list[tuple[float, ...]] = []
        end = time.monotonic() + duration_s
        t0 = None
        last = time.monotonic()
        while time.monotonic() < end:
            s = self.io.read_sensors(min(0.1, max(0.0, end - time.monotonic())))
            self._note()
            if s is None:
                if time.monotonic() - last > 0.5:
                    raise Refused(f"car {self.entry.id}: no IMU and encoder samples from node {self.entry.node_id} "
                                  "for 0.5 s (is every node powered and on the bus?)")
                continue
            last = time.monotonic()
            t0 = s.timestamp_s if t0 is None else t0
            imu, e = s.imu, s.encoders
            rows.append((s.timestamp_s - t0, imu.gyro_pitch_rad_s, imu.gyro_yaw_rad_s, imu.accel_x_m_s2,
                         imu.accel_z_m_s2, e.left_counts, e.right_counts))
            if command is not None:
                self.io.write_motor(command)
            if on_set is not None:
                on_set(len(rows))
        a = np.array(rows, dtype=float).reshape(-1, 7)
        return Samples(a[:, 0], a[:, 1], a[:, 2], a[:, 3], a[:, 4], a[:, 5:7].astype(np.int64))

    def listen(self, duration_s: float) -> None:
        """Take every frame for ``duration_s`` [s] (heartbeats, status, samples) without sending.

        Raises
        ------
        BusOffError
            The bus went bus-off.
        """
        end = time.monotonic() + duration_s
        while time.monotonic() < end:
            self.io.poll()
            self._note()
            time.sleep(0.002)

    def disarm(self) -> None:
        """Send torque zero with enable off (also the driver's re-arm after a watchdog trip)."""
        self.io.write_motor(MotorCommand(self.entry.node_id, 0.0, 0.0, False))

    def close(self) -> None:
        self.bus.close()


def open_car(fleet: Fleet, robot: str, bus_arg: str | None = None) -> CarLink:
    """Open car ``robot``'s bus (its ``can:`` block, or ``--bus INTERFACE[:CHANNEL]``).

    Raises
    ------
    ConfigError
        An unknown robot or a bad ``can:`` block.
    BusError
        The interface cannot be opened.
    """
    entry = fleet.car(robot)
    bus = open_bus(CanConfig.resolve(entry.can or None, fleet.source, bus_arg))
    return CarLink(bus, entry, fleet.scenario.rates.control_hz)
