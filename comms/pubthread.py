"""A Zenoh publisher on its own thread, fed by a bounded queue (drop-oldest, counted).

For processes that publish many keys off their control path (the plant's ground
truth, the lockstep clock). ``put`` never blocks and never enters Zenoh.
"""
from __future__ import annotations

import threading
from collections import deque
from typing import Any

import zenoh

from comms.session import ZenohConfig, open_session


class QueuedPublisher:
    """Publish ``(key, payload)`` pairs from a background thread.

    Parameters
    ----------
    cfg : ZenohConfig
        Session to open (owned and closed here).
    queue_len : int
        Bound of the queue; the oldest item is dropped (and counted) beyond it.
    """

    def __init__(self, cfg: ZenohConfig, queue_len: int = 4096) -> None:
        self.session = open_session(cfg)
        self._pubs: dict[str, Any] = {}
        self._q: deque[tuple[str, bytes]] = deque(maxlen=queue_len)
        self._cv = threading.Condition()
        self._stop = False
        self.published = 0
        self.drops = 0
        self.errors = 0
        self._thread = threading.Thread(target=self._run, name="zenoh-queued-pub", daemon=True)
        self._thread.start()

    def put(self, key: str, payload: bytes) -> None:
        """Queue one sample (non-blocking)."""
        with self._cv:
            if len(self._q) == self._q.maxlen:
                self.drops += 1
            self._q.append((key, payload))
            self._cv.notify()

    def _run(self) -> None:
        while True:
            with self._cv:
                while not self._q and not self._stop:
                    self._cv.wait()
                items = list(self._q)
                self._q.clear()
                stop = self._stop
            for key, payload in items:
                try:
                    pub = self._pubs.get(key)
                    if pub is None:
                        pub = self._pubs[key] = self.session.declare_publisher(
                            key, congestion_control=zenoh.CongestionControl.BLOCK)
                    pub.put(payload)
                    self.published += 1
                except Exception:  # noqa: BLE001 - a closing session must not kill the thread
                    self.errors += 1
            if stop and not items:
                return

    def close(self, timeout_s: float = 2.0) -> None:
        """Send what is queued, then close the session."""
        with self._cv:
            self._stop = True
            self._cv.notify()
        self._thread.join(timeout=timeout_s)
        for p in self._pubs.values():
            try:
                p.undeclare()
            except Exception:  # noqa: BLE001
                pass
        try:
            self.session.close()
        except Exception:  # noqa: BLE001
            pass
