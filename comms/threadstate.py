"""A workaround, kept because the beacon latency target needs it: Zenoh's threads keep a Python thread state.

zenoh-python runs a direct callback (``Callback(..., indirect=False)``) on a Zenoh thread, a
thread Python did not start, through PyO3's ``Python::with_gil``. On such a thread each call
creates a ``PyThreadState`` and deletes it after (PyO3/pyo3#2495), which costs more than
everything BeaconLink does with a beacon. :func:`keep_thread_state` makes one
``PyGILState_Ensure`` (public C API) that is never released, so the state outlives the call and
later calls only take and give back the GIL.

Safe at exit only because nothing enters Python from these threads during finalisation: every
BeaconLink closes its subscribers at exit (:func:`comms.session.close_at_exit`).
``tests/test_threadstate.py`` fails when zenoh-python or PyO3 keep the state themselves (then
delete this module) or when this stops keeping it.
"""
from __future__ import annotations

import ctypes
import threading

#: At most this many threads keep a state (about 1 KiB each, for the life of the process).
MAX_THREADS = 64

#: Idents of the threads that keep their state; callers test ``get_ident() not in kept`` first.
kept: set[int] = set()
get_ident = threading.get_ident
_lock = threading.Lock()
_pythonapi = getattr(ctypes, "pythonapi", None)  # CPython only
_ensure = None if _pythonapi is None else _pythonapi.PyGILState_Ensure
if _ensure is not None:
    _ensure.argtypes = []
    _ensure.restype = ctypes.c_int


def keep_thread_state() -> bool:
    """Keep the calling thread's Python thread state until the process ends (idempotent).

    Call it from a callback on a thread Python did not start (the GIL is held there).

    Returns
    -------
    bool
        True when the calling thread keeps its state; False when :data:`MAX_THREADS` threads
        already do, or this is not CPython.
    """
    t = get_ident()
    if t in kept:
        return True
    if _ensure is None:
        return False
    with _lock:
        if t in kept:
            return True
        if len(kept) >= MAX_THREADS:
            return False
        _ensure()  # the GIL is held: this only raises the nesting count of this thread's state
        kept.add(t)
    return True
