"""firmware_py.firmware: the shell's small pure helpers."""
from __future__ import annotations

import pytest

from firmware_py.firmware import predict_position


@pytest.mark.parametrize("x, v, age, want", [
    (1.0, 0.5, 0.0, 1.0),          # a fresh beacon is used as it is
    (1.0, 0.5, 0.02, 1.01),        # 20 ms old at 0.5 m/s: 1 cm further on
    (-2.0, -0.5, 0.01, -2.005),    # reversing
    (1.0, 0.5, -0.003, 1.0),       # a negative age (clock step) is not extrapolated backwards
    (1.0, 0.5, 5.0, 1.1),          # clipped at 0.2 s
])
def test_predict_position(x: float, v: float, age: float, want: float) -> None:
    assert predict_position(x, v, age) == pytest.approx(want, abs=1e-12)


def test_freeze_heap_makes_a_full_collection_cheap() -> None:
    """After ``freeze_heap`` the start-up objects are in the permanent generation: not walked."""
    import gc

    from firmware_py.firmware import freeze_heap

    before = gc.get_freeze_count()
    try:
        freeze_heap()
        assert gc.get_freeze_count() > before + 10_000  # numpy, numba, ... are imported here
    finally:
        gc.unfreeze()


class _StandInIO:
    """A stand-in for hal.car_io.CarIO (only ``read_sensors``): one set per step below ``n_sets``, then none."""

    def __init__(self, n_sets: int) -> None:
        self.n_sets, self.given_for, self.shell = n_sets, -1, None

    def read_sensors(self, timeout_s: float) -> object | None:
        k = self.shell.k
        if k < self.n_sets and self.given_for != k:
            self.given_for = k
            return object()
        return None


class _StandInShell:
    """A stand-in for CarShell: counts cycles and what each one got."""

    dt = 0.001

    def __init__(self, io: _StandInIO) -> None:
        self.io, self.k, self.overruns = io, 0, 0
        io.shell = self
        self.loop_period_s = self.compute_s = 0.0
        self.got: list[bool] = []

    def cycle(self, sensors: object | None) -> None:
        self.got.append(sensors is not None)
        self.k += 1


def test_timer_loop_ends_when_the_plant_stops_after_the_duration() -> None:
    """Past ``end_step``, two periods without sensors end the loop before the core sees a timeout; before it,
    missing sensors go to the core (which faults on them)."""
    from firmware_py.firmware import run_timer

    shell = _StandInShell(_StandInIO(n_sets=30))
    assert run_timer(shell, steps=200, speed=1.0, stop=[False], end_step=20, end_after_missing=2) is True
    assert shell.got[-1] is False and shell.got[:-1].count(False) == 0  # the core saw one missing period
    assert 30 <= shell.k < 200

    early = _StandInShell(_StandInIO(n_sets=5))  # sensors stop before end_step: the core gets every miss
    assert run_timer(early, steps=15, speed=1.0, stop=[False], end_step=20, end_after_missing=2) is False
    assert early.got.count(False) >= 3
