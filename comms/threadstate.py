"""Keep the Python thread state of Zenoh's network threads, which run our direct callbacks.

A callback that zenoh-python runs directly on one of Zenoh's threads (a thread Python did
not start) enters Python through PyO3's ``Python::with_gil``: ``PyGILState_Ensure`` on the
way in and ``PyGILState_Release`` on the way out. On a thread with no thread state of its
own, that pair *creates* a ``PyThreadState`` for every call and deletes it again after
(PyO3/pyo3#2495: "Thread state is lost between calls to ``Python::with_gil``"). On the
beacon path that costs more than everything BeaconLink does with the beacon: p50 latency
11-32 us lower once the thread keeps its state (bench/bench_beacons.py, "Session 13").

:func:`keep_thread_state` makes one ``PyGILState_Ensure`` that is never released, on the
thread that calls it. The thread state's nesting count then never falls back to zero, so
each later ``Ensure`` / ``Release`` pair only takes and gives back the GIL. This is the
pattern CPython's C-API docs give for foreign threads that call into Python repeatedly
("keep an outer ``PyGILState_Ensure`` outstanding for the thread's lifetime", python/cpython
gh-146219). The price is one thread state (about a kilobyte) per Zenoh thread that has run
a callback, for the life of the process: Zenoh's runtime keeps a handful of worker threads.
Thread states of threads that have ended are freed with the interpreter; :data:`MAX_THREADS`
bounds how many are kept at all.

Not a new risk at exit: a Zenoh thread that calls into Python while the interpreter is
finalising meets the same ``PyGILState_Ensure`` with or without a kept state; BeaconLink
undeclares its subscribers (no more callbacks) in ``close``.
"""
from __future__ import annotations

import ctypes
import threading

#: At most this many threads keep their state (a bound on the memory, should Zenoh ever start
#: and end threads for its callbacks); the rest go on creating one per call.
MAX_THREADS = 64

#: Idents of the threads that keep their state. Read it, don't change it: callers on the beacon
#: path inline ``if get_ident() not in kept: keep_thread_state()`` to skip even the call.
kept: set[int] = set()
_lock = threading.Lock()
_pythonapi = getattr(ctypes, "pythonapi", None)  # CPython only
_ensure = None if _pythonapi is None else _pythonapi.PyGILState_Ensure
if _ensure is not None:
    _ensure.argtypes = []
    _ensure.restype = ctypes.c_int
get_ident = threading.get_ident


def keep_thread_state() -> bool:
    """Keep the calling thread's Python thread state until the process ends.

    Call it from inside a callback that runs on a thread Python did not start (holding
    the GIL, as every Python callback does). Idempotent per thread, and cheap after the first
    call: a set lookup.

    Returns
    -------
    bool
        True when the calling thread keeps its state (now, or from an earlier call); False
        when :data:`MAX_THREADS` threads already do, or this is not CPython.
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
