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
from typing import Any, Mapping, Sequence

import numpy as np

import yaml

from base.car import POSITIVE, SECTIONS, CarModel, checked_values, flatten, load_car_model
from base.config import Scenario
from base.errors import ConfigError

TRUTH_DEFAULT_PATH = pathlib.Path(__file__).with_name("truth_default.yaml")
#: Seeds the truth_spread draws apart from the plant's noise (which uses the scenario seed alone).
SPREAD_STREAM = 27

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


#: The truth fields a ``truth_spread:`` may scatter (every float parameter).
SPREADABLE = tuple(f.name for f in fields(CarTruth) if f.type in ("float", float))


def _layered(model: CarModel, layers: Sequence[tuple[str, Mapping[str, Any] | None]], source: str,
             scale: Mapping[str, float] | None = None) -> CarTruth:
    flat: dict[str, Any] = asdict(model)
    flat.update(flatten(yaml.safe_load(TRUTH_DEFAULT_PATH.read_text()), str(TRUTH_DEFAULT_PATH), "", _NAMES,
                        TRUTH_SECTIONS))
    prefix = "truth."
    for prefix, block in layers:
        flat.update(flatten(block or {}, source, prefix, _NAMES, TRUTH_SECTIONS))
    for k, f in (scale or {}).items():
        flat[k] = flat[k] * f
    return CarTruth(**checked_values(CarTruth, flat, source, prefix, POSITIVE + ("fall_pitch_rad",),
                                     signed=("gain_mismatch",)))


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
    return _layered(model, [("truth.", truth)], source)


def load_car_params(overrides: Mapping[str, Any] | None = None, source: str = "<scenario>") -> CarTruth:
    """The default car with ``overrides`` (any :class:`CarTruth` field) as its truth."""
    return load_truth(load_car_model(), overrides, source)


def truths_for(scenario: Scenario) -> list[CarTruth]:
    """The cars a scenario's plant simulates, in robot order.

    Each is the robot's nominal car, the simulator's defaults, the scenario's ``truth:``, the robot's
    own ``truth:``, and last a seeded uniform scatter of ``truth_spread:`` (each named field times
    1 + U(-f, f), drawn per car in robot order, then per field in name order).

    Raises
    ------
    ConfigError
        Naming the file and the field of the first wrong value.
    """
    bad = sorted(set(scenario.truth_spread) - set(SPREADABLE))
    if bad:
        raise ConfigError(scenario.source, f"truth_spread.{bad[0]}", f"one of {', '.join(SPREADABLE)}", bad[0])
    rng = np.random.Generator(np.random.PCG64([scenario.seed, SPREAD_STREAM]))
    out = []
    for i, r in enumerate(scenario.robots):
        scale = {k: 1.0 + rng.uniform(-f, f) for k, f in sorted(scenario.truth_spread.items())}
        out.append(_layered(r.car, [("truth.", scenario.truth), (f"robots[{i}].truth.", r.truth)], scenario.source,
                            scale))
    return out
