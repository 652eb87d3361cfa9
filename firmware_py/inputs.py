"""One cycle's readings (:class:`CycleInputs`) and the pure packing of them into the core's inputs.

The shell reads the world (sensors, bus and driver health, beacons, reference) into a
:class:`CycleInputs`; :class:`CoreInputPack` turns that into the core's input arrays with no clock,
no I/O and no allocation of arrays: the same readings give the same inputs, in lockstep, real time
and re-simulation alike.
"""
from __future__ import annotations

from dataclasses import dataclass
from typing import Mapping, Sequence

import numpy as np

from comms.messages import Beacon, Reference, SafetyMode
from comms.remote import integrate_reference
from firmware_py import core
from firmware_py.safety import Mode
from hal.car_io import SensorSet

#: A neighbour in these modes is not steering (torque off, or held by the remote's STOP): it leaves the
#: consensus, as a stale one does.
NOT_CONTROLLING = (SafetyMode.STANDBY, SafetyMode.FAULT, SafetyMode.HOLD, SafetyMode.KILLED)
#: Longest a neighbour's beacon is carried forward at its own speed, s (older: a clock step or a stale
#: beacon the staleness table drops anyway).
MAX_BEACON_AGE_S = 0.2


def predict_position(x_m: float, v_m_s: float, age_s: float) -> float:
    """A neighbour's observer position carried forward ``age_s`` seconds at its speed [m].

    Ages outside 0..MAX_BEACON_AGE_S are clipped.
    """
    return x_m + v_m_s * min(max(age_s, 0.0), MAX_BEACON_AGE_S)


@dataclass(slots=True)
class CycleInputs:
    """What one cycle read from the world, before it is packed for the core.

    Attributes
    ----------
    sensors : SensorSet or None
        This period's sensor set; None when none arrived (the core keeps the previous one).
    sensor_age_s : float
        How long before the cycle's time the set was sampled, s.
    bus_off : bool
        The CAN controller is bus-off.
    driver_fault : bool
        The motor driver reports a fault or a tripped watchdog.
    arm : bool
        A re-arm was asked for since the previous cycle.
    beacons : mapping of str to Beacon, or None
        The neighbours' beacons this step uses (a missing key: none); None keeps the previous
        cycle's (lockstep: the same beacon sequence number).
    beacon_ages_s : mapping of str to float
        Their ages, s (absent: 0, taken as they are).
    reference : Reference or None
        The remote's reference (None: none, or stale).
    reference_age_s : float
        How long to integrate it forward, s.
    stop, kill : bool
        The remote's STOP (or the dead-man's) and KILL, accepted this cycle.
    """

    sensors: SensorSet | None
    sensor_age_s: float
    bus_off: bool
    driver_fault: bool
    arm: bool
    beacons: Mapping[str, Beacon] | None
    beacon_ages_s: Mapping[str, float]
    reference: Reference | None
    reference_age_s: float = 0.0
    stop: bool = False
    kill: bool = False


class CoreInputPack:
    """The core's input arrays for one car, filled in place every cycle.

    Parameters
    ----------
    hears : sequence of str
        The neighbours this car hears, in the order of the neighbour columns.
    offsets_m : sequence of float
        Their formation offsets, m.

    Attributes
    ----------
    inp : ndarray, shape (1,) of :data:`firmware_py.records.INPUT`
    enc : ndarray of int64, shape (1, 2)
        Encoder counts (unwrapped).
    nb_x, nb_v, nb_w, nb_offsets : ndarray, shape (1, len(hears))
        Neighbours' observer positions [m], speeds [m/s], weights (1: used, 0: missing) and offsets [m].
    missing : list of str
        The neighbours without a usable beacon.
    """

    def __init__(self, hears: Sequence[str], offsets_m: Sequence[float]) -> None:
        m = len(hears)
        self.hears = tuple(hears)
        self.nb_offsets = np.array([list(offsets_m)], dtype=np.float64).reshape(1, m)
        self.nb_x, self.nb_v, self.nb_w = np.zeros((1, m)), np.zeros((1, m)), np.zeros((1, m))
        self.inp = core.new_inputs(1)
        self.enc = np.zeros((1, 2), dtype=np.int64)
        self.missing: list[str] = list(self.hears)

    def fill(self, got: CycleInputs, mode: int) -> None:
        """Pack one cycle's readings (pure: no clock, no I/O).

        Parameters
        ----------
        got : CycleInputs
        mode : int
            The car's :class:`firmware_py.safety.Mode`: a driver fault is an input only in BALANCING
            (in STANDBY the driver is off).
        """
        inp, s = self.inp[0], got.sensors
        if s is not None:
            imu, enc = s.imu, s.encoders
            inp["gyro_pitch_rad_s"], inp["gyro_yaw_rad_s"] = imu.gyro_pitch_rad_s, imu.gyro_yaw_rad_s
            inp["accel_x_m_s2"], inp["accel_z_m_s2"] = imu.accel_x_m_s2, imu.accel_z_m_s2
            self.enc[0, 0], self.enc[0, 1] = enc.left_counts, enc.right_counts
        inp["sensors_valid"] = s is not None
        inp["sensor_age_s"] = got.sensor_age_s
        inp["bus_off"] = got.bus_off
        inp["driver_fault"] = got.driver_fault and (mode == Mode.BALANCING or mode == Mode.HOLD)
        inp["arm"] = got.arm
        inp["stop"], inp["kill"] = got.stop, got.kill
        if got.beacons is not None:
            self.neighbours(got.beacons, got.beacon_ages_s)
        inp["ref_x_m"], inp["ref_v_m_s"], inp["ref_weight"] = self.reference(got)

    def neighbours(self, beacons: Mapping[str, Beacon], ages_s: Mapping[str, float]) -> None:
        """The neighbours' observer states: a beacon of a steering neighbour is used, carried forward
        by its age at its own speed; the others weigh 0."""
        x, v, w = self.nb_x, self.nb_v, self.nb_w
        w[:] = 0.0
        for i, j in enumerate(self.hears):
            b = beacons.get(j)
            if b is not None and b.mode not in NOT_CONTROLLING:
                x[0, i] = predict_position(b.obs_x_m, b.obs_v_m_s, ages_s.get(j, 0.0))
                v[0, i], w[0, i] = b.obs_v_m_s, 1.0
        self.missing = [j for i, j in enumerate(self.hears) if w[0, i] == 0.0]

    @staticmethod
    def reference(got: CycleInputs) -> tuple[float, float, float]:
        """(x_r [m], v_r [m/s], weight): the reference integrated over its age; weight 0 without one."""
        if got.reference is None:
            return 0.0, 0.0, 0.0
        xr, vr = integrate_reference(got.reference, got.reference_age_s)
        return xr, vr, 1.0
