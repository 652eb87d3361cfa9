"""Shell cost: one firmware step (read the inputs, pack them, step the core, encode the command) against
the compiled core's step alone, for one car that hears two neighbours, on a ``virtual`` bus.

Shell path, per step: ``CarShell.step`` (``read_inputs``: bus health, driver status, the link's
snapshot; ``CoreInputPack.fill``; ``core.step_packed``; ``CarIO.prepare_motor``). Baseline, per step:
``core.step_packed`` on the same arrays. The link is a real-time stand-in that returns the same two
fresh beacons every step (a Zenoh session would measure Zenoh). Both run alternately in short blocks;
the headline is the best block of each, the least disturbed by other processes.
"""
from __future__ import annotations

import statistics
import sys
import time
from pathlib import Path

sys.path.insert(0, str(Path(__file__).resolve().parent.parent))

from comms.messages import Beacon  # noqa: E402
from firmware_py import core  # noqa: E402
from firmware_py.shell import CarShell  # noqa: E402
from hal.bus import CanConfig, open_bus  # noqa: E402
from hal.car_io import CarIO, SensorSet  # noqa: E402
from hal.frames import EncoderSample, ImuSample  # noqa: E402
from tools.bench import Figure  # noqa: E402

BLOCK = 500
BLOCKS = 30
SCENARIO = Path(__file__).resolve().parent.parent / "scenarios" / "paper" / "first_order_undirected.yaml"


class _Snapshot:
    def __init__(self, beacons: dict[str, Beacon]) -> None:
        self.neighbours, self.ages_s = beacons, {j: 0.01 for j in beacons}
        self.missing: list[str] = []


class _FreshLink:
    """STAND-IN for a real-time BeaconLink (a RealTimeLink): the same fresh beacons every step, no reference."""

    reference_timeout_s = 1.0

    def __init__(self, hears: list[str]) -> None:
        self.snap = _Snapshot({j: Beacon(0.0, j, 0, 0.5, 0.1, 0.5, 0.1) for j in hears})

    def now(self) -> float:
        return 0.0

    def snapshot(self, now_s: float) -> _Snapshot:
        return self.snap

    def reference_received(self) -> None:
        return None

    def publish_beacon(self, beacon: Beacon) -> None:
        pass

    def publish_telemetry(self, telemetry: object) -> None:
        pass

    def alive_peers(self) -> set[str]:
        return set()

    def counters(self) -> dict[str, int]:
        return {}

    def close(self) -> None:
        pass


def _block(fn, n: int) -> float:
    t = time.perf_counter()
    for _ in range(n):
        fn()
    return (time.perf_counter() - t) / n * 1e6


def run() -> list[Figure]:
    from base.config import load_scenario

    sc = load_scenario(str(SCENARIO))
    hears = sc.topology.hears(sc.robot_ids)
    robot = next(r for r in sc.robots if len(hears[r.id]) >= 2)
    bus = open_bus(CanConfig("virtual", f"bench-shell-{time.monotonic_ns()}"))
    try:
        shell = CarShell(sc, robot.id, CarIO(bus, robot.node_id), _FreshLink(list(hears[robot.id])), lockstep=False)
        s = SensorSet(ImuSample(robot.node_id, 0.0, 0.0, 0.0, 9.81), EncoderSample(robot.node_id, 0, 0), 0.0)
        p = shell.pack

        def shell_step() -> None:
            shell.step(s, 0.0)

        def core_step() -> None:
            core.step_packed(shell.step_configs[0], shell.state, p.inp, p.enc, p.nb_x, p.nb_v, p.nb_offsets, p.nb_w,
                             shell.dt)

        rounds: dict[str, list[float]] = {"shell": [], "core": []}
        for i in range(BLOCKS):
            for name, fn in (("shell", shell_step), ("core", core_step))[:: 1 if i % 2 else -1]:
                rounds[name].append(_block(fn, BLOCK))
    finally:
        bus.close()
    best = {k: min(v) for k, v in rounds.items()}
    med = {k: statistics.median(v) for k, v in rounds.items()}
    period_us = 1e6 / sc.rates.control_hz
    return [
        Figure(f"firmware shell step, 1 car hearing 2 (best of {BLOCKS} x {BLOCK})", best["shell"], "us",
               "core.step_packed alone", best["core"], f"<= {0.05 * period_us:g} (5 % of the period)",
               best["shell"] <= 0.05 * period_us),
        Figure("firmware shell step, median block", med["shell"], "us", "core.step_packed alone, median",
               med["core"]),
    ]


if __name__ == "__main__":
    for f in run():
        print(f)
