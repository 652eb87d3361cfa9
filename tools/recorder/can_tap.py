"""The recorder's CAN tap: every frame of a HAL bus, in batches, on a thread of its own."""
from __future__ import annotations

import threading
import time
from typing import TYPE_CHECKING

from base.errors import DualbeaconError
from tools import foxglove as fx
from tools.recorder.recorder import Recorder

if TYPE_CHECKING:
    from hal.bus import CanBus

__all__ = ["CanTap", "CAN_POLL_S", "DRAIN_LIMIT_S"]

#: CanTap's default receive batching: sleep this long when the socket is empty, s. Each wake-up costs
#: more CPU than a frame, and a frame's log time is its kernel receive timestamp whenever it is read.
CAN_POLL_S = 0.02
#: :meth:`CanTap.stop` logs the tap's backlog for at most this long [s] (an interface without receive
#: timestamps could otherwise keep it draining while its senders run).
DRAIN_LIMIT_S = 1.0


class CanTap(threading.Thread):
    """Receive every frame of a HAL bus and feed the recorder (its own thread).

    Parameters
    ----------
    bus : hal.bus.CanBus
        An open bus (the tap closes it when it stops).
    recorder : Recorder
        Where frames go.
    poll_s : float, optional
        Batch the receive (default :data:`CAN_POLL_S`, 20 ms): take every frame
        the socket holds, then sleep ``poll_s``. The socket's receive buffer
        (:data:`hal.backends.rcvbuf.RCVBUF_BYTES`) keeps what arrives meanwhile, so nothing
        is lost, and the thread wakes once a poll rather than once a frame (a
        wake-up costs more CPU than the frame). Batching does not move a frame
        in time: its log time and ``timestamp_s`` are both the interface's
        receive time (kernel timestamps on socketcan and udp_multicast). 0
        waits for each frame.

    :meth:`stop` drains: every frame received before it is logged, so a tap
    that fell behind (its process starved of CPU) loses none of its backlog.

    Not python-can's ``Notifier``: it wakes its thread for every frame, reads
    through python-can's own receive path rather than the HAL's (health,
    malformed-datagram counts), and its ``stop`` leaves what is still queued
    unread. ``bench/bench_recorder.py`` measures the two side by side.
    """

    def __init__(self, bus: CanBus, recorder: Recorder, poll_s: float = CAN_POLL_S) -> None:
        super().__init__(name=f"can-tap:{getattr(bus, 'channel', '?')}", daemon=True)
        self.bus = bus
        self.recorder = recorder
        self.poll_s = float(poll_s)
        self.frames = 0
        self.error: BaseException | None = None
        self._stop_at: float | None = None   # epoch s of stop(); frames received before it are drained

    def run(self) -> None:
        rec, recv, poll_s = self.recorder, self.bus.recv, self.poll_s
        timeout_s = 0.0 if poll_s > 0 else 0.05
        try:
            while True:
                stop_at = self._stop_at  # read before the receive: what was queued before stop() is logged
                f = recv(timeout_s)
                if f is None:
                    if stop_at is not None:
                        return
                    if poll_s > 0:
                        time.sleep(poll_s)  # the socket is empty: let frames gather
                    continue
                if stop_at is not None and (f.timestamp_s > stop_at or time.time() > stop_at + DRAIN_LIMIT_S):
                    return  # received after stop() (the senders may still be running): the drain is done
                if f.channel is None:
                    f.channel = self.bus.channel
                rec.on_can_frame(f)  # log time: the interface's receive time (kernel timestamp), not now
                self.frames += 1
        except DualbeaconError as exc:  # BusOffError / BusError: note it, stop tapping
            self.error = exc
            rec.event(time.time_ns(), fx.ERROR, f"CAN tap stopped: {exc}", "recorder")
        except BaseException as exc:  # pragma: no cover - a bug; keep the log going
            self.error = exc

    def stop(self, timeout_s: float = 2.0) -> None:
        """Log every frame the interface received before this call (a recorder that fell behind has a
        backlog in its socket), then stop; wait at most ``timeout_s`` [s]."""
        self._stop_at = time.time()
        if self.is_alive():
            self.join(timeout_s)
        self.recorder.loss.can_malformed = self.bus.health().rx_malformed
        try:
            self.bus.close()
        except Exception:
            pass
