"""The recorder's Zenoh tap: every sample under ``dualbeacon/<fleet>/**``, stamped at receipt."""
from __future__ import annotations

import threading
import time
from collections import deque
from typing import Any

from comms.messages import alive_key, fleet_wildcard
from tools import foxglove as fx
from tools.recorder.recorder import Recorder

__all__ = ["ZenohTap", "RECORDER_TOKEN", "ZENOH_POLL_S", "ZENOH_FIFO"]

#: The recorder's liveliness token name, ``dualbeacon/<fleet>/alive/recorder``.
RECORDER_TOKEN = "recorder"
#: ZenohTap's default: sleep this long when its queue is empty, s; and the queue's size, samples
#: (~45 s of the 3-car SITL's ~1400 samples/s).
ZENOH_POLL_S = 0.005
ZENOH_FIFO = 1 << 16


class ZenohTap:
    """Subscribe to ``dualbeacon/<fleet>/**`` and feed the recorder.

    Parameters
    ----------
    session : zenoh.Session
        An open session (from :func:`comms.session.open_session`); closed by :meth:`stop`.
    fleet : str
        Fleet name.
    recorder : Recorder
        Where samples go.
    poll_s : float, optional
        Batch the samples (default :data:`ZENOH_POLL_S`, 5 ms): Zenoh's
        callback only stamps each sample with its receive time and queues it,
        and a thread of the tap's own takes all it holds, then sleeps
        ``poll_s``; as for :class:`CanTap`, the thread wakes once a poll,
        not once a sample. The log time is the receive time either way. 0
        handles each sample in Zenoh's callback instead.
    capacity : int, optional
        Queue size, samples (default :data:`ZENOH_FIFO`). When it is full,
        Zenoh's callback waits for the tap to drain it (so Zenoh holds back
        the session's receive), and nothing is dropped here.
    """

    def __init__(self, session: Any, fleet: str, recorder: Recorder, poll_s: float = ZENOH_POLL_S,
                 capacity: int = ZENOH_FIFO) -> None:
        self.session = session
        self.recorder = recorder
        self.poll_s = float(poll_s)
        self.capacity = int(capacity)
        self.samples = 0
        self.key = fleet_wildcard(fleet)
        self._stopping = False
        self._thread: threading.Thread | None = None
        self._queue: deque[tuple[int, Any]] = deque()
        if self.poll_s > 0:
            self._sub = session.declare_subscriber(self.key, self._stamp)
            self._thread = threading.Thread(target=self._poll, name="zenoh-tap", daemon=True)
            self._thread.start()
        else:
            self._sub = session.declare_subscriber(self.key, self._on_sample)
        # Declared after the subscriber: a peer that sees this token already knows the subscription
        # (the SITL's firmware and plant wait for it, so nothing is published before the recorder listens).
        self._token = session.liveliness().declare_token(alive_key(fleet, RECORDER_TOKEN))

    def _on_sample(self, sample: Any, recv_ns: int | None = None) -> None:
        self.samples += 1
        t_ns = time.time_ns() if recv_ns is None else recv_ns
        try:
            self.recorder.on_zenoh(str(sample.key_expr), sample.payload.to_bytes(), t_ns)
        except Exception as exc:  # never kill Zenoh's thread (or the tap's)
            self.recorder.event(time.time_ns(), fx.ERROR, f"recorder failed on {sample.key_expr}: {exc}", "recorder")

    def _stamp(self, sample: Any) -> None:
        """Zenoh's callback: the receive time and the sample, queued for the tap's thread."""
        q = self._queue
        while len(q) >= self.capacity and not self._stopping:
            time.sleep(0.001)           # hold Zenoh's receive back until the tap catches up
        q.append((time.time_ns(), sample))

    def _poll(self) -> None:
        q, on_sample, poll_s = self._queue, self._on_sample, self.poll_s
        while True:
            stopping = self._stopping  # read before draining: what was queued before stop() is logged
            if q:
                t_ns, sample = q.popleft()
                on_sample(sample, t_ns)
            elif stopping:
                return
            else:
                time.sleep(poll_s)

    def stop(self, timeout_s: float = 2.0) -> None:
        self._stopping = True
        if self._thread is not None and self._thread.is_alive():
            self._thread.join(timeout_s)
        for ent in (self._token, self._sub):
            try:
                ent.undeclare()
            except Exception:
                pass
        try:
            self.session.close()
        except Exception:
            pass
