"""A fake clock for the firmware's timer loop: a stand-in for the ``time`` module (its ``clock``)."""
from __future__ import annotations


class FakeClock:
    """FAKE CLOCK standing in for the ``time`` module (the loop's ``clock``): ``sleep`` advances a
    virtual clock at once, so a drifting sensor stream can run for minutes of virtual time in milliseconds
    (a real sensor node with its own crystal is out of reach here)."""

    EPOCH = 1.8e9

    def __init__(self, oversleep_s: float = 0.0, tick_s: float = 1e-7) -> None:
        self.now = 100.0
        self.oversleep_s = oversleep_s   # each sleep wakes this much late (a VM's timer wake-up)
        self.tick_s = tick_s             # each reading of the clock takes this long (so a spin ends)
        self.woke: list[float] = []      # the clock when each sleep ended

    def monotonic(self) -> float:
        self.now += self.tick_s
        return self.now

    def time(self) -> float:
        return self.now + self.EPOCH

    def sleep(self, s: float) -> None:
        self.now += max(0.0, s) + self.oversleep_s
        self.woke.append(self.now)
