"""A Zenoh publisher on its own thread, fed by a bounded queue (drop-oldest, counted).

For processes that publish many keys off their control path (the plant's ground
truth, the lockstep clock). ``put`` never blocks and never enters Zenoh.
"""
from __future__ import annotations

import functools
import os
import threading
import weakref
from collections import deque
from typing import Any

import zenoh

from comms.session import ZenohConfig, close_at_exit, open_session


class Wakeup:
    """Wake one thread blocked in :meth:`wait`: an eventfd (a pipe where ``os.eventfd`` is missing).

    Why not a ``queue.SimpleQueue`` or a ``threading.Condition``: :meth:`set` is an
    ``os.write``, which releases the GIL for the system call, and the thread it wakes takes
    the free GIL at once. A lock-based hand-off keeps the GIL in the waking thread, so the
    woken thread sleeps a second time, on the GIL, until the waker's next blocking call.
    The price is a system call in :meth:`set` (~10 us with the woken thread's first steps):
    fine for a few hundred wake-ups a second.

    Wake-ups do not queue up: any number of :meth:`set` calls before a :meth:`wait` end that
    one wait. Call :meth:`set` outside any lock the woken thread takes next, or it wakes only
    to block on that lock. The fd is closed by :meth:`close`, which must not race a
    :meth:`set` or :meth:`wait` (the fd number could be reused): :class:`Doorbell` closes it
    only when it is garbage (``weakref.finalize``).
    """

    def __init__(self) -> None:
        if hasattr(os, "eventfd"):
            self._r = self._w = os.eventfd(0, os.EFD_CLOEXEC)
            self._eventfd = True
        else:  # pragma: no cover - Linux has eventfd
            self._r, self._w = os.pipe()
            os.set_blocking(self._w, False)
            self._eventfd = False
        self.closed = False

    def set(self) -> None:
        """Wake the waiting thread (or make its next :meth:`wait` return at once)."""
        if self._eventfd:
            os.eventfd_write(self._w, 1)
        else:  # pragma: no cover
            try:
                os.write(self._w, b"\0")
            except BlockingIOError:  # the pipe is full: a wake-up is pending anyway
                pass

    def wait(self) -> None:
        """Block (GIL released) until :meth:`set` has been called since the last wait returned."""
        if self._eventfd:
            os.eventfd_read(self._r)
        else:  # pragma: no cover
            os.read(self._r, 4096)

    def close(self) -> None:
        """Close the fd(s); idempotent."""
        if self.closed:
            return
        self.closed = True
        for fd in {self._r, self._w}:
            try:
                os.close(fd)
            except OSError:
                pass


class Doorbell:
    """The hand-off between producer threads and one consumer thread that sleeps on a :class:`Wakeup`.

    A producer appends to its queue under :attr:`lock` and there takes the bell's state,
    ``wake, bell.armed = bell.armed, False``; after the lock, ``if wake: bell.ring()``. The consumer
    drains under the lock and, finding nothing, sets ``bell.armed = True`` (still under the lock) and
    calls :meth:`wait`. Only the first append after the consumer armed writes the eventfd, so a burst
    costs one wake-up, and none is lost: an append after the consumer's last look finds it armed.
    :meth:`stop` wakes it for the last time (it checks :attr:`stopping` when it finds nothing).

    :attr:`ring` and :attr:`wait` are the eventfd system calls themselves (``functools.partial`` of
    ``os.eventfd_write`` / ``os.eventfd_read``), not Python methods: on the beacon path every Python
    frame runs cold, at several us each. The fd lives as long as this object (``weakref.finalize``), not until
    :meth:`stop`: a producer racing the stop can never write to a closed or reused fd.

    Attributes
    ----------
    lock : threading.Lock
    armed : bool
        The consumer sleeps (or is about to): the next append must ring.
    stopping : bool
    ring, wait : callable
        Wake the consumer (outside :attr:`lock`); the consumer sleeps until rung (GIL released).
    """

    __slots__ = ("lock", "armed", "stopping", "ring", "wait", "_wakeup", "__weakref__")

    def __init__(self) -> None:
        self.lock = threading.Lock()
        self._wakeup = w = Wakeup()
        # not at exit (the OS closes it then): a producer still ringing would write to a closed or reused fd
        weakref.finalize(self, w.close).atexit = False
        self.armed = True
        self.stopping = False
        if w._eventfd:
            self.ring = functools.partial(os.eventfd_write, w._w, 1)
            self.wait = functools.partial(os.eventfd_read, w._r)
        else:  # pragma: no cover - Linux has eventfd
            self.ring, self.wait = w.set, w.wait

    def stop(self) -> None:
        """Tell the consumer to finish and wake it; appends after this never ring."""
        with self.lock:
            self.stopping = True
            self.armed = False
        self.ring()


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
        # a Doorbell, not a Condition: the woken thread gets the GIL at once (see Wakeup)
        self._bell = Doorbell()
        self.published = 0
        self.drops = 0
        self.errors = 0
        self._closed = False
        self._thread = threading.Thread(target=self._run, name="zenoh-queued-pub", daemon=True)
        self._thread.start()
        close_at_exit(self)

    def put(self, key: str, payload: bytes) -> None:
        """Queue one sample (non-blocking)."""
        bell = self._bell
        with bell.lock:
            if len(self._q) == self._q.maxlen:
                self.drops += 1
            self._q.append((key, payload))
            wake, bell.armed = bell.armed, False
        if wake:
            bell.ring()

    def _run(self) -> None:
        bell = self._bell
        while True:
            bell.wait()
            while True:  # until the queue is empty, then sleep again
                with bell.lock:
                    items = list(self._q)
                    self._q.clear()
                    if not items:
                        if bell.stopping:
                            return
                        bell.armed = True
                        break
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

    def close(self, timeout_s: float = 2.0) -> None:
        """Send what is queued, then close the session (idempotent)."""
        if self._closed:
            return
        self._closed = True
        self._bell.stop()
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
