"""Fleet files: a real deployment's cars and formation (``kind: fleet``), and its loader.

A fleet file holds what a real deployment needs and a simulation does not: per car its CAN node id,
channel and bitrate, its car parameter file (with its ``calibration:`` section), its Zenoh endpoints
and its keys directory (``dualbeacon keys``). Its formation (observer, gains, controller, limits,
topology, rates, offsets) uses the scenario's own keys and is checked by the scenario loader. A
scenario may name a fleet with ``fleet_file:`` and add what only a simulation has (``x0``, a
reference, a duration, ``truth``, faults). Every error names the file and the field.
"""
from __future__ import annotations

import math
import pathlib
from dataclasses import dataclass, field, replace
from typing import Any, Mapping

import yaml

from base.car import CarModel, load_car_model
from base.config import Scenario, parse_scenario
from base.errors import ConfigError

KIND = "fleet"
#: Keys of a fleet file's ``cars[]`` entry that are the deployment's, not the formation's.
CAR_KEYS = ("can", "car_file", "zenoh", "keys")
#: Top-level keys a fleet file may hold: the formation's, in the scenario's layout.
FORMATION_KEYS = ("kind", "name", "fleet", "rates", "observer", "gains", "controller", "limits", "topology",
                  "cars", "car", "zenoh", "can")
#: What a scenario adds to a fleet: what only a simulation has.
SIM_KEYS = ("duration", "seed", "noise", "reference", "truth", "truth_spread", "faults", "plant_faults")


@dataclass(frozen=True)
class Calibration:
    """A car file's ``calibration:`` section (``dualbeacon car calibrate-imu`` / ``calibrate-odometry``).

    Attributes
    ----------
    gyro_bias_rad_s : float
        The pitch gyro's reading at rest [rad/s].
    pitch_offset_rad : float
        The IMU's mounting pitch: what it reads with the car upright [rad].
    wheel_radius_left_m, wheel_radius_right_m : float or None
        Each wheel's rolling radius from its measured counts per metre [m]; None: the nominal.
    imu_date, odometry_date : str or None
        When each was measured (ISO 8601).
    """

    gyro_bias_rad_s: float = 0.0
    pitch_offset_rad: float = 0.0
    wheel_radius_left_m: float | None = None
    wheel_radius_right_m: float | None = None
    imu_date: str | None = None
    odometry_date: str | None = None

    @property
    def imu_done(self) -> bool:
        return self.imu_date is not None


@dataclass(frozen=True)
class CarEntry:
    """One car of a fleet file.

    Attributes
    ----------
    id : str
    node_id : int
        Its CAN node id, 1..63.
    can : dict
        Its ``can:`` block (``interface``, ``channel``, ``bitrate``), the fleet's with the car's on top.
    car_file : pathlib.Path or None
        Its car parameter file (absolute); None: the fleet's ``car:`` block.
    car : base.car.CarModel
        The nominal car that file gives.
    calibration : Calibration
        That file's calibration section (zero when none).
    zenoh : dict
        Its ``zenoh:`` block (``listen``, ``connect``: real addresses).
    keys : pathlib.Path or None
        Its keys directory (absolute); None: the fleet runs insecure.
    """

    id: str
    node_id: int
    can: dict[str, Any]
    car_file: pathlib.Path | None
    car: CarModel
    calibration: Calibration
    zenoh: dict[str, Any] = field(default_factory=dict)
    keys: pathlib.Path | None = None


@dataclass(frozen=True)
class Fleet:
    """A validated fleet: its cars and the formation (as a scenario, for the firmware and the tools).

    ``scenario`` is the formation with a scenario's defaults for what a fleet does not say (or, loaded
    from a scenario, that scenario itself). ``plant_faults`` is a scenario's block of emulated car
    faults as written (:func:`sim_plant.car_faults.parse_fault_block` checks it).
    """

    source: str
    cars: tuple[CarEntry, ...]
    scenario: Scenario
    plant_faults: dict[str, Any] = field(default_factory=dict)

    def car(self, robot_id: str) -> CarEntry:
        """The car ``robot_id``; a ConfigError lists the known ones."""
        for c in self.cars:
            if c.id == robot_id:
                return c
        raise ConfigError(self.source, "cars[].id", f"one of {', '.join(c.id for c in self.cars)}", robot_id)


def _read_yaml(path: pathlib.Path, what: str) -> Any:
    try:
        text = path.read_text()
    except OSError as exc:
        raise ConfigError(str(path), "(file)", f"a readable {what}", exc.strerror) from None
    try:
        return yaml.safe_load(text)
    except yaml.YAMLError as exc:
        mark = getattr(exc, "problem_mark", None)
        where = f"line {mark.line + 1}, column {mark.column + 1}" if mark else "(file)"
        raise ConfigError(str(path), where, "valid YAML", getattr(exc, "problem", str(exc))) from None


def _number(doc: Mapping[str, Any], key: str, source: str, where: str, positive: bool = False) -> float | None:
    v = doc.get(key)
    if v is None:
        return None
    if isinstance(v, bool) or not isinstance(v, (int, float)) or not math.isfinite(v) or (positive and v <= 0):
        raise ConfigError(source, f"{where}.{key}", "a positive finite number" if positive else "a finite number", v)
    return float(v)


def _mapping(v: Any, source: str, where: str, allowed: tuple[str, ...]) -> dict[str, Any]:
    if v is None:
        return {}
    if not isinstance(v, Mapping):
        raise ConfigError(source, where, "a mapping", v)
    for k in v:
        if k not in allowed:
            raise ConfigError(source, f"{where}.{k}", f"one of {', '.join(allowed)}", k)
    return dict(v)


def parse_calibration(doc: Any, source: str, car: CarModel) -> Calibration:
    """A car file's ``calibration:`` section, checked.

    Raises
    ------
    ConfigError
        Naming the file and the field (``calibration.imu.gyro_bias_rad_s``).
    """
    d = _mapping(doc, source, "calibration", ("imu", "odometry"))
    imu = _mapping(d.get("imu"), source, "calibration.imu", ("gyro_bias_rad_s", "pitch_offset_rad", "date",
                                                                    "gyro_std_rad_s", "samples"))
    odo = _mapping(d.get("odometry"), source, "calibration.odometry",
                   ("counts_per_m_left", "counts_per_m_right", "distance_m", "date"))
    pitch = _number(imu, "pitch_offset_rad", source, "calibration.imu") or 0.0
    if abs(pitch) > 0.5:
        raise ConfigError(source, "calibration.imu.pitch_offset_rad", "a mounting pitch within 0.5 rad", pitch)
    radius = []
    for side in ("left", "right"):
        cpm = _number(odo, f"counts_per_m_{side}", source, "calibration.odometry", positive=True)
        radius.append(None if cpm is None else car.counts_per_rev / (2.0 * math.pi * cpm))
    for sec, where in ((imu, "imu"), (odo, "odometry")):
        if "date" in sec and not isinstance(sec["date"], str):
            sec["date"] = str(sec["date"])
    return Calibration(gyro_bias_rad_s=_number(imu, "gyro_bias_rad_s", source, "calibration.imu") or 0.0,
                       pitch_offset_rad=pitch, wheel_radius_left_m=radius[0], wheel_radius_right_m=radius[1],
                       imu_date=imu.get("date"), odometry_date=odo.get("date"))


def load_car_file(path: pathlib.Path, base: CarModel | None = None) -> tuple[CarModel, Calibration]:
    """A car parameter file: the nominal car (``base/car_default.yaml``'s layout) and its calibration.

    Raises
    ------
    ConfigError
        Naming the file and the field.
    """
    doc = _read_yaml(path, "car parameter file") or {}
    if not isinstance(doc, Mapping):
        raise ConfigError(str(path), "(top level)", "a mapping of car parameters", doc)
    params = {k: v for k, v in doc.items() if k != "calibration"}
    car = load_car_model(params, str(path), "", base=base)
    return car, parse_calibration(doc.get("calibration"), str(path), car)


def write_calibration(path: pathlib.Path, section: str, values: Mapping[str, Any]) -> None:
    """Replace the ``calibration.<section>`` of a car file with ``values`` (the rest kept).

    Raises
    ------
    ConfigError
        When the file cannot be read or written.
    """
    doc = _read_yaml(path, "car parameter file") if path.exists() else {}
    doc = dict(doc or {})
    cal = dict(doc.get("calibration") or {})
    cal[section] = dict(values)
    doc["calibration"] = cal
    tmp = path.with_name(path.name + ".tmp")
    try:
        tmp.write_text(yaml.safe_dump(doc, sort_keys=False))
        tmp.replace(path)
    except OSError as exc:
        raise ConfigError(str(path), "(file)", "a writable car parameter file", exc.strerror) from None


def _resolve(base_dir: pathlib.Path, v: Any, source: str, where: str) -> pathlib.Path:
    if not isinstance(v, str) or not v:
        raise ConfigError(source, where, "a path", v)
    p = pathlib.Path(v)
    return p if p.is_absolute() else base_dir / p


def parse_fleet(doc: Any, source: str, sim: Mapping[str, Any] | None = None) -> Fleet:
    """A fleet document, checked; ``sim`` adds a scenario's simulation-only keys.

    Raises
    ------
    ConfigError
        Naming ``source`` and the field (``cars[1].can.bitrate``).
    """
    if not isinstance(doc, Mapping):
        raise ConfigError(source, "(top level)", "a mapping (a fleet file)", doc)
    if doc.get("kind") != KIND:
        raise ConfigError(source, "kind", f"'{KIND}'", doc.get("kind"))
    for k in doc:
        if k not in FORMATION_KEYS:
            raise ConfigError(source, k, f"one of {', '.join(FORMATION_KEYS)}", k)
    base_dir = pathlib.Path(source).parent
    cars_doc = doc.get("cars")
    if not isinstance(cars_doc, list) or not cars_doc:
        raise ConfigError(source, "cars", "a non-empty list of cars", cars_doc)
    fleet_can = _mapping(doc.get("can"), source, "can", ("interface", "channel", "bitrate", "options"))
    nominal = load_car_model(doc.get("car"), source)
    robots, entries = [], []
    sim_robots = {r.get("id"): r for r in (sim or {}).get("robots", []) if isinstance(r, Mapping)}
    for i, cd in enumerate(cars_doc):
        nm = f"cars[{i}]"
        if not isinstance(cd, Mapping):
            raise ConfigError(source, nm, "a mapping", cd)
        robot = {k: v for k, v in cd.items() if k not in CAR_KEYS}
        extra = set(robot) - {"id", "offset", "node_id", "car"}
        if extra:
            raise ConfigError(source, f"{nm}.{sorted(extra)[0]}", "one of id, offset, node_id, car, "
                              + ", ".join(CAR_KEYS), sorted(extra)[0])
        if "node_id" not in cd:
            raise ConfigError(source, f"{nm}.node_id", "a CAN node id from 1 to 63 (a real car's must be given)")
        can = {**fleet_can, **_mapping(cd.get("can"), source, f"{nm}.can", ("interface", "channel", "bitrate",
                                                                              "options"))}
        br = can.get("bitrate")
        if br is not None and (isinstance(br, bool) or not isinstance(br, int) or not 10_000 <= br <= 1_000_000):
            raise ConfigError(source, f"{nm}.can.bitrate", "a bitrate from 10000 to 1000000 bit/s", br)
        zen = _mapping(cd.get("zenoh"), source, f"{nm}.zenoh", ("listen", "connect"))
        for key in ("listen", "connect"):
            eps = zen.get(key, [])
            if not isinstance(eps, list) or not all(isinstance(e, str) and "/" in e and ":" in e for e in eps):
                raise ConfigError(source, f"{nm}.zenoh.{key}", "a list of endpoints like tcp/192.168.1.20:7447", eps)
        car, cal = nominal, Calibration()
        car_file = None
        if "car_file" in cd:
            car_file = _resolve(base_dir, cd["car_file"], source, f"{nm}.car_file")
            if not car_file.exists():
                raise ConfigError(source, f"{nm}.car_file", "an existing car parameter file", str(car_file))
            car, cal = load_car_file(car_file, nominal)
        keys = _resolve(base_dir, cd["keys"], source, f"{nm}.keys") if "keys" in cd else None
        if keys is not None and not keys.is_dir():
            raise ConfigError(source, f"{nm}.keys", "a keys directory (dualbeacon keys)", str(keys))
        sim_r = sim_robots.get(cd.get("id"), {})
        robots.append({**robot, **{k: v for k, v in sim_r.items() if k in ("x0", "truth")}})
        entries.append((nm, cd.get("id"), can, car_file, car, cal, zen, keys))
    sc_doc = {k: v for k, v in doc.items() if k not in ("kind", "cars")}
    sc_doc["robots"] = robots
    sc_doc.setdefault("name", pathlib.Path(source).stem)
    sc_doc.setdefault("duration", 1.0)
    for k, v in (sim or {}).items():
        if k not in ("robots", "fleet_file", "plant_faults"):
            sc_doc[k] = v
    sc = parse_scenario(sc_doc, source)
    by_id = {r.id: r for r in sc.robots}
    cars = tuple(CarEntry(rid, by_id[rid].node_id, can, cf, car, cal, zen, keys)
                 for _nm, rid, can, cf, car, cal, zen, keys in entries)
    # the firmware designs each car on its own file's parameters
    sc = replace(sc, robots=tuple(replace(r, car=c.car) for r, c in zip(sc.robots, cars)))
    return Fleet(source, cars, sc, dict((sim or {}).get("plant_faults") or {}))


def fleet_from_scenario(sc: Scenario) -> Fleet:
    """A plain scenario as a fleet: each robot with the scenario's ``can:`` and no car file."""
    cars = tuple(CarEntry(r.id, r.node_id, dict(sc.can), None, r.car, Calibration()) for r in sc.robots)
    return Fleet(sc.source, cars, sc)


def parse_document(doc: Any, source: str) -> Fleet:
    """A parsed fleet file, scenario naming one (``fleet_file:``, relative to ``source``'s directory), or
    plain scenario, as a fleet. A scenario naming a fleet keeps ``source`` as its scenario's source.

    Raises
    ------
    ConfigError
        Naming the file and the field of the first wrong value.
    """
    if isinstance(doc, Mapping) and doc.get("kind") == KIND:
        return parse_fleet(doc, source)
    if isinstance(doc, Mapping) and "fleet_file" in doc:
        fp = _resolve(pathlib.Path(source).parent, doc["fleet_file"], source, "fleet_file")
        if not fp.exists():
            raise ConfigError(source, "fleet_file", "an existing fleet file", str(fp))
        for k in doc:
            if k not in SIM_KEYS + ("fleet_file", "robots", "name"):
                raise ConfigError(source, k, "a simulation key (" + ", ".join(SIM_KEYS) + ") beside fleet_file", k)
        fleet = parse_fleet(_read_yaml(fp, "fleet file"), str(fp), doc)
        return replace(fleet, scenario=replace(fleet.scenario, source=source))
    return fleet_from_scenario(parse_scenario(doc, source))


def load_fleet(path: str | pathlib.Path) -> Fleet:
    """A fleet file, a scenario that names one (``fleet_file:``), or a plain scenario, as a fleet.

    Raises
    ------
    ConfigError
        Naming the file and the field of the first wrong value.
    """
    p = pathlib.Path(path)
    return parse_document(_read_yaml(p, "fleet or scenario file"), str(p))
