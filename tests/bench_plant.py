"""An emulated car on the bench for the ``dualbeacon car`` tests: the plant's nodes (with faults, on a
stand or pushed) stepping in real time on a thread, on a python-can ``virtual`` bus of this process."""
from __future__ import annotations

import contextlib
import itertools
import pathlib
import threading
from typing import Iterator

import yaml

from base.fleet import load_fleet
from hal.bus import open_bus
from hal.car_io import PlantBusIO
from sim_plant.car_faults import parse_fault_args
from sim_plant.plant_process import PlantNodes, run_realtime
from tools.car.link import CarLink

_channel = itertools.count()


def write_fleet(tmp: pathlib.Path, car: dict | None = None, ids: tuple[str, ...] = ("A", "B")) -> pathlib.Path:
    """A fleet file of cars ``ids`` (node ids 1..), each with a car file in ``tmp``; its path."""
    cars = []
    for i, rid in enumerate(ids):
        cf = tmp / f"car_{rid}.yaml"
        cf.write_text(yaml.safe_dump(dict(car or {"wheel_radius_m": 0.0335})))
        cars.append({"id": rid, "node_id": i + 1, "offset": 2.0 * i, "car_file": cf.name,
                     "can": {"interface": "virtual", "channel": "unused", "bitrate": 500000}})
    doc = {"kind": "fleet", "name": "bench", "observer": "first_order",
           "topology": {"directed": False, "edges": [[ids[0], ids[-1]]] if len(ids) > 1 else []}, "cars": cars}
    path = tmp / "fleet.yaml"
    path.write_text(yaml.safe_dump(doc, sort_keys=False))
    return path


@contextlib.contextmanager
def bench(fleet_path: pathlib.Path, robot: str = "A", faults: tuple[str, ...] = (), mode: str | None = "stand",
          seed: int = 1) -> Iterator[tuple[PlantNodes, CarLink]]:
    """The fleet's cars on the bench with ``faults`` (``ROBOT:KIND[=VALUE]``), and a link to ``robot``."""
    fleet = load_fleet(fleet_path)
    sc = fleet.scenario.with_overrides(None, seed)
    chan = f"bench{next(_channel)}"
    plant_bus = open_bus({"interface": "virtual", "channel": chan})
    nodes = PlantNodes(sc, PlantBusIO(plant_bus, [r.node_id for r in sc.robots]), None,
                       parse_fault_args(faults, sc.robot_ids), mode)
    stop = [False]
    th = threading.Thread(target=run_realtime, args=(nodes, 10 ** 7, 1.0, stop), daemon=True)
    link = CarLink(open_bus({"interface": "virtual", "channel": chan}), fleet.car(robot),
                   sc.rates.control_hz)
    th.start()
    try:
        yield nodes, link
    finally:
        stop[0] = True
        th.join(5.0)
        link.close()
        plant_bus.close()
