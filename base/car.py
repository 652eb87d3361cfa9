"""The nominal car: the physical parameters a controller may know, and their loader.

These are what a builder measures on the bench (masses, radius, inertias, motor limits, encoder
resolution) and what the firmware designs its model, CSI and LQR on. What only a simulator knows
(sensor noise, motor gain mismatch, the angle past which a car is down) extends this class in
:mod:`sim_plant.params`.
"""
from __future__ import annotations

import math
import pathlib
from dataclasses import asdict, dataclass, fields
from typing import Any, Mapping

import yaml

from base.errors import ConfigError

DEFAULT_PATH = pathlib.Path(__file__).with_name("car_default.yaml")

#: The YAML layout's sections: ``section.key`` -> the flat field name.
SECTIONS: dict[str, dict[str, str]] = {
    "motor": {"torque_max_nm": "torque_max_nm", "current_lag_s": "current_lag_s",
              "friction_nm_s_rad": "friction_nm_s_rad"},
    "imu": {"height_m": "imu_height_m"},
    "encoder": {"counts_per_rev": "counts_per_rev"},
}
#: Fields that must be > 0 (the rest must be >= 0).
POSITIVE = ("body_mass_kg", "wheel_mass_kg", "wheel_radius_m", "com_height_m", "body_inertia_kg_m2",
            "yaw_inertia_kg_m2", "track_width_m", "gravity_m_s2", "torque_max_nm", "current_lag_s",
            "counts_per_rev")


@dataclass(frozen=True)
class CarModel:
    """Nominal physical parameters of one car (SI units; the names carry them)."""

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
    imu_height_m: float
    counts_per_rev: int


def flatten(doc: Mapping[str, Any], path: str, prefix: str, names: set[str],
            sections: Mapping[str, Mapping[str, str]]) -> dict[str, Any]:
    """A nested car document (``motor: {torque_max_nm: ...}``) as flat field names.

    Parameters
    ----------
    doc : mapping
        The parsed YAML block.
    path : str
        The file it came from, for errors.
    prefix : str
        The block's dotted place in that file (``car.``), for errors.
    names : set of str
        The flat fields allowed at the top level.
    sections : mapping
        The nested sections allowed, each a mapping of its keys to flat field names.

    Raises
    ------
    ConfigError
        On an unknown key or a section that is not a mapping.
    """
    if not isinstance(doc, Mapping):
        raise ConfigError(path, prefix.rstrip(".") or "(top level)", "a mapping of car parameters", doc)
    flat: dict[str, Any] = {}
    for k, v in doc.items():
        if k in sections:
            if not isinstance(v, Mapping):
                raise ConfigError(path, f"{prefix}{k}", "a mapping", v)
            for kk, vv in v.items():
                if kk not in sections[k]:
                    raise ConfigError(path, f"{prefix}{k}.{kk}", f"one of {sorted(sections[k])}", kk)
                flat[sections[k][kk]] = vv
        elif k in names:
            flat[k] = v
        else:
            raise ConfigError(path, f"{prefix}{k}", "a known car parameter (see base/car_default.yaml)", k)
    return flat


def checked_values(cls: type, flat: Mapping[str, Any], source: str, prefix: str,
                   positive: tuple[str, ...], signed: tuple[str, ...] = ()) -> dict[str, Any]:
    """Every field of dataclass ``cls`` from ``flat``, checked: finite, >= 0 (> 0 for ``positive``).

    Raises
    ------
    ConfigError
        Naming ``source`` and ``prefix + field`` for the first wrong value.
    """
    out: dict[str, Any] = {}
    for f in fields(cls):
        v = flat.get(f.name)
        if isinstance(v, bool) or not isinstance(v, (int, float)) or not math.isfinite(v):
            raise ConfigError(source, f"{prefix}{f.name}", "a finite number", v)
        if f.name not in signed and v < 0:
            raise ConfigError(source, f"{prefix}{f.name}", "a non-negative number", v)
        if f.name in positive and v <= 0:
            raise ConfigError(source, f"{prefix}{f.name}", "a positive number", v)
        if f.type in ("int", int):
            if float(v) != int(v):
                raise ConfigError(source, f"{prefix}{f.name}", "a whole number", v)
            v = int(v)
        else:
            v = float(v)
        out[f.name] = v
    return out


def default_car_document() -> dict[str, Any]:
    """The nominal defaults, flat (``base/car_default.yaml``)."""
    return flatten(yaml.safe_load(DEFAULT_PATH.read_text()), str(DEFAULT_PATH), "",
                   {f.name for f in fields(CarModel)}, SECTIONS)


def load_car_model(overrides: Mapping[str, Any] | None = None, source: str = "<scenario>",
                   prefix: str = "car.", base: CarModel | None = None) -> CarModel:
    """The default car (or ``base``) with ``overrides`` (a config's ``car:`` block) applied.

    Raises
    ------
    ConfigError
        On an unknown parameter, or a value that is not finite, negative, or zero where it must be positive.
    """
    flat = asdict(base) if base is not None else default_car_document()
    flat.update(flatten(overrides or {}, source, prefix, {f.name for f in fields(CarModel)}, SECTIONS))
    return CarModel(**checked_values(CarModel, flat, source, prefix, POSITIVE))
