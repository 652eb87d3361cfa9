"""Car parameters: loaded from ``car_default.yaml`` with a scenario's overrides."""
from __future__ import annotations

import math
import pathlib
from dataclasses import dataclass, fields
from typing import Any

import yaml

from base.errors import ConfigError

DEFAULT_PATH = pathlib.Path(__file__).with_name("car_default.yaml")


@dataclass(frozen=True)
class CarParams:
    """Physical parameters of one car (SI units, names carry them)."""

    body_mass_kg: float
    wheel_mass_kg: float
    wheel_radius_m: float
    wheel_inertia_kg_m2: float
    com_height_m: float
    body_inertia_kg_m2: float
    yaw_inertia_kg_m2: float
    track_width_m: float
    gravity_m_s2: float
    torque_max_nm: float
    current_lag_s: float
    friction_nm_s_rad: float
    gain_mismatch: float
    imu_height_m: float
    gyro_noise_rad_s: float
    gyro_bias_rad_s: float
    accel_noise_m_s2: float
    counts_per_rev: int
    fall_pitch_rad: float


_NESTED = {"motor": {"torque_max_nm": "torque_max_nm", "current_lag_s": "current_lag_s",
                     "friction_nm_s_rad": "friction_nm_s_rad", "gain_mismatch": "gain_mismatch"},
           "imu": {"height_m": "imu_height_m", "gyro_noise_rad_s": "gyro_noise_rad_s",
                   "gyro_bias_rad_s": "gyro_bias_rad_s", "accel_noise_m_s2": "accel_noise_m_s2"},
           "encoder": {"counts_per_rev": "counts_per_rev"}}


def _flatten(doc: dict[str, Any], path: str, prefix: str) -> dict[str, Any]:
    flat: dict[str, Any] = {}
    names = {f.name for f in fields(CarParams)}
    for k, v in doc.items():
        if k in _NESTED:
            if not isinstance(v, dict):
                raise ConfigError(path, f"{prefix}{k}", "a mapping", v)
            for kk, vv in v.items():
                if kk not in _NESTED[k]:
                    raise ConfigError(path, f"{prefix}{k}.{kk}", f"one of {sorted(_NESTED[k])}", kk)
                flat[_NESTED[k][kk]] = vv
        elif k in names:
            flat[k] = v
        else:
            raise ConfigError(path, f"{prefix}{k}", "a known car parameter (see sim_plant/car_default.yaml)", k)
    return flat


def load_car_params(overrides: dict[str, Any] | None = None, source: str = "<scenario>") -> CarParams:
    """The default car, with ``overrides`` (a scenario's ``car:`` block) applied.

    Raises
    ------
    ConfigError
        On an unknown parameter or a non-positive value where one is required.
    """
    base = _flatten(yaml.safe_load(DEFAULT_PATH.read_text()), str(DEFAULT_PATH), "")
    base.update(_flatten(overrides or {}, source, "car."))
    out: dict[str, Any] = {}
    for f in fields(CarParams):
        v = base.get(f.name)
        if isinstance(v, bool) or not isinstance(v, (int, float)) or not math.isfinite(v):
            raise ConfigError(source, f"car.{f.name}", "a finite number", v)
        if f.name not in ("gain_mismatch",) and v < 0:
            raise ConfigError(source, f"car.{f.name}", "a non-negative number", v)
        out[f.name] = int(v) if f.name == "counts_per_rev" else float(v)
    for must in ("body_mass_kg", "wheel_mass_kg", "wheel_radius_m", "com_height_m", "body_inertia_kg_m2",
                 "yaw_inertia_kg_m2", "track_width_m", "gravity_m_s2", "torque_max_nm", "current_lag_s",
                 "counts_per_rev", "fall_pitch_rad"):
        if out[must] <= 0:
            raise ConfigError(source, f"car.{must}", "a positive number", out[must])
    return CarParams(**out)
