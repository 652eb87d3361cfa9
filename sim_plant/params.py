"""The simulated car's truth: the nominal car plus what only a simulator knows.

A plant simulates a :class:`CarTruth`: the nominal :class:`base.car.CarModel` (``base/car_default.yaml``
with a scenario's ``car:`` block), then the simulator's own parameters (``truth_default.yaml``: sensor
noise and bias, motor gain mismatch, the fall angle), then the scenario's ``truth:`` block, which may
override any of them. Where ``truth:`` changes a nominal field, the plant's car differs from the one
its firmware was designed for.
"""
from __future__ import annotations

import pathlib
from dataclasses import asdict, dataclass, fields
from typing import Any, Mapping

import yaml

from base.car import POSITIVE, SECTIONS, CarModel, checked_values, flatten, load_car_model
from base.config import Scenario

TRUTH_DEFAULT_PATH = pathlib.Path(__file__).with_name("truth_default.yaml")

#: The truth's YAML sections: the nominal car's, with the simulator's keys added.
TRUTH_SECTIONS: dict[str, dict[str, str]] = {
    "motor": {**SECTIONS["motor"], "gain_mismatch": "gain_mismatch"},
    "imu": {**SECTIONS["imu"], "gyro_noise_rad_s": "gyro_noise_rad_s", "gyro_bias_rad_s": "gyro_bias_rad_s",
            "accel_noise_m_s2": "accel_noise_m_s2"},
    "encoder": dict(SECTIONS["encoder"]),
}


@dataclass(frozen=True)
class CarTruth(CarModel):
    """A simulated car: the nominal parameters plus the simulator's own (SI units)."""

    gain_mismatch: float
    gyro_noise_rad_s: float
    gyro_bias_rad_s: float
    accel_noise_m_s2: float
    fall_pitch_rad: float


_NAMES = {f.name for f in fields(CarTruth)}


def load_truth(model: CarModel, truth: Mapping[str, Any] | None = None, source: str = "<scenario>") -> CarTruth:
    """The plant's car: the nominal ``model``, the simulator's defaults, then ``truth`` on top.

    Parameters
    ----------
    model : base.car.CarModel
        The nominal car (a scenario's ``car:`` block on the defaults).
    truth : mapping, optional
        A scenario's ``truth:`` block: any field of :class:`CarTruth`, in the same layout.
    source : str
        The file it came from, for errors.

    Raises
    ------
    ConfigError
        Naming the file and the field (``truth.x``) of the first wrong value.
    """
    flat: dict[str, Any] = asdict(model)
    flat.update(flatten(yaml.safe_load(TRUTH_DEFAULT_PATH.read_text()), str(TRUTH_DEFAULT_PATH), "", _NAMES,
                        TRUTH_SECTIONS))
    flat.update(flatten(truth or {}, source, "truth.", _NAMES, TRUTH_SECTIONS))
    return CarTruth(**checked_values(CarTruth, flat, source, "truth.", POSITIVE + ("fall_pitch_rad",),
                                     signed=("gain_mismatch",)))


def load_car_params(overrides: Mapping[str, Any] | None = None, source: str = "<scenario>") -> CarTruth:
    """The default car with ``overrides`` (any :class:`CarTruth` field) as its truth."""
    return load_truth(load_car_model(), overrides, source)


def truth_for(scenario: Scenario) -> CarTruth:
    """The car a scenario's plant simulates: its ``car:`` model with its ``truth:`` block on top."""
    return load_truth(scenario.car, scenario.truth, scenario.source)
