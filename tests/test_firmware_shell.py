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
