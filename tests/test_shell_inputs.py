"""The shell's pure part: one cycle's readings (CycleInputs) packed into the core's inputs."""
from __future__ import annotations

import dataclasses
from typing import Any

import numpy as np
import pytest

from comms.messages import Beacon, Reference, SafetyMode
from comms.remote import integrate_reference
from firmware_py import core
from firmware_py.inputs import CoreInputPack, CycleInputs
from firmware_py.safety import Mode
from hal.car_io import SensorSet
from hal.frames import EncoderSample, ImuSample


def sensors(gyro: float = 0.1, left: int = 7) -> SensorSet:
    return SensorSet(ImuSample(1, gyro, 0.2, 0.3, 9.7), EncoderSample(1, left, left + 1), 0.0)


def beacon(sender: str, obs_x: float, obs_v: float, mode: SafetyMode = SafetyMode.BALANCING) -> Beacon:
    return Beacon(0.0, sender, 0, obs_x - 0.1, obs_v, obs_x, obs_v, mode)


def reading(**kw: Any) -> CycleInputs:
    """A quiet cycle's readings (a fresh set, no beacons, no reference), with ``kw`` replaced."""
    return dataclasses.replace(CycleInputs(sensors(), 0.0, False, False, False, {}, {}, None), **kw)


def test_the_same_readings_give_the_same_inputs() -> None:
    ref = Reference(1.0, 3, 0.5, 0.5, 0.0)
    got = reading(beacons={"B": beacon("B", 1.0, 0.5)}, beacon_ages_s={"B": 0.02}, reference=ref, reference_age_s=0.01)
    a, b = CoreInputPack(["B", "C"], [1.0, 2.0]), CoreInputPack(["B", "C"], [1.0, 2.0])
    a.fill(got, Mode.BALANCING)
    a.fill(got, Mode.BALANCING)        # filling twice changes nothing: no state carried but the arrays
    b.fill(got, Mode.BALANCING)
    for x, y in ((a.inp, b.inp), (a.enc, b.enc), (a.nb_x, b.nb_x), (a.nb_v, b.nb_v), (a.nb_w, b.nb_w)):
        assert np.array_equal(x, y)
    assert a.inp[0]["gyro_pitch_rad_s"] == 0.1 and a.enc.tolist() == [[7, 8]] and a.inp[0]["sensors_valid"] == 1.0
    assert a.nb_x[0, 0] == pytest.approx(1.01) and a.nb_w.tolist() == [[1.0, 0.0]] and a.missing == ["C"]
    xr, vr = integrate_reference(ref, 0.01)
    assert a.inp[0]["ref_x_m"] == xr and a.inp[0]["ref_v_m_s"] == vr and a.inp[0]["ref_weight"] == 1.0


def test_a_missing_set_keeps_the_previous_values_and_says_invalid() -> None:
    p = CoreInputPack([], [])
    p.fill(reading(sensors=sensors(gyro=0.4, left=9)), Mode.BALANCING)
    p.fill(reading(sensors=None, sensor_age_s=0.005), Mode.BALANCING)
    assert p.inp[0]["gyro_pitch_rad_s"] == 0.4 and p.enc.tolist() == [[9, 10]]
    assert p.inp[0]["sensors_valid"] == 0.0 and p.inp[0]["sensor_age_s"] == 0.005


@pytest.mark.parametrize("mode", [SafetyMode.STANDBY, SafetyMode.FAULT])
def test_a_neighbour_that_is_not_steering_leaves_the_consensus(mode: SafetyMode) -> None:
    p = CoreInputPack(["B", "C"], [1.0, 2.0])
    p.fill(reading(beacons={"B": beacon("B", 1.0, 0.5, mode), "C": beacon("C", 2.0, 0.5)}), Mode.BALANCING)
    assert p.nb_w.tolist() == [[0.0, 1.0]] and p.missing == ["B"]


def test_lockstep_keeps_the_previous_beacons_when_told_so() -> None:
    p = CoreInputPack(["B"], [1.0])
    p.fill(reading(beacons={"B": beacon("B", 1.5, 0.3)}), Mode.BALANCING)
    p.fill(reading(beacons=None), Mode.BALANCING)
    assert p.nb_x.tolist() == [[1.5]] and p.nb_w.tolist() == [[1.0]]
    p.fill(reading(beacons={}), Mode.BALANCING)
    assert p.nb_w.tolist() == [[0.0]] and p.missing == ["B"]


def test_a_driver_fault_is_an_input_only_while_balancing() -> None:
    p = CoreInputPack([], [])
    p.fill(reading(driver_fault=True), Mode.STANDBY)
    assert p.inp[0]["driver_fault"] == 0.0
    p.fill(reading(driver_fault=True, bus_off=True, arm=True), Mode.BALANCING)
    assert p.inp[0]["driver_fault"] == 1.0 and p.inp[0]["bus_off"] == 1.0 and p.inp[0]["arm"] == 1.0
    p.fill(reading(reference=None), Mode.BALANCING)
    assert p.inp[0]["ref_weight"] == 0.0
