"""The recorder's clock for the 3D view: :meth:`Recorder.tick` at a fixed rate."""
from __future__ import annotations

import threading
import time

from tools.recorder.recorder import Recorder

__all__ = ["VizTimer", "VIZ_HZ"]

#: Rate of ``/viz/scene``, ``/tf`` and ``/formation/gaps``, Hz.
VIZ_HZ = 20.0


class VizTimer(threading.Thread):
    """Call :meth:`Recorder.tick` at ``hz`` on its own thread."""

    def __init__(self, recorder: Recorder, hz: float = VIZ_HZ) -> None:
        super().__init__(name="viz-timer", daemon=True)
        self.recorder, self.period_s = recorder, 1.0 / hz
        self._stopping = False

    def run(self) -> None:
        nxt = time.monotonic()
        while not self._stopping:
            nxt += self.period_s
            time.sleep(max(0.0, nxt - time.monotonic()))
            self.recorder.tick()

    def stop(self) -> None:
        self._stopping = True
        if self.is_alive():
            self.join(1.0)
