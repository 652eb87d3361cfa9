"""Process scheduling for the SITL's control processes: SCHED_FIFO, or a nice value and a short slice.

Linux 6.6 replaced CFS with EEVDF. Under EEVDF a task asks for a *slice* (3 ms by default) and gets a
virtual deadline one slice ahead. Since 6.12 a SCHED_OTHER task may ask for a shorter slice with
``sched_setattr(2)``'s ``sched_runtime`` (0.1-100 ms); a task with an earlier deadline may preempt the
running one when it wakes. A control loop that sleeps to each deadline and then runs for a fraction of
a millisecond is exactly such a task: with a 0.1 ms slice it gets the CPU when it wakes instead of at
the end of another process's 3 ms slice. The nice value still sets its share of the CPU.

Python has no ``os.sched_setattr``, so :func:`set_slice` calls the system call through ctypes. The
attributes are per thread and inherited by the threads started afterwards; :func:`set_realtime_priority`
and :func:`pin_cpus` set them on every thread the process has (the Zenoh session's, the publisher
threads), so a process calls them once its start-up work is done, just before its loop. Called first,
the start-up (imports done, ~0.3 s of scipy and numba warm-up, a full garbage collection) would run
under SCHED_FIFO and keep a CPU from every other real-time loop of the same priority (a firmware
restarted beside running ones, the processes of one host starting beside another's), long enough to
trip a driver's watchdog. For the same reason the I/O threads run one priority below the control
loop: at its priority, Zenoh threads busy with a peer that joins would hold the CPUs from every
control loop.
"""
from __future__ import annotations

import ctypes
import gc
import os
import platform
import struct
import threading
import time

#: ``sched_setattr`` / ``sched_getattr`` system call numbers by machine (asm-generic on arm64 and riscv).
_SYSCALLS = {"x86_64": (314, 315), "aarch64": (274, 275), "arm64": (274, 275), "riscv64": (274, 275)}
#: ``struct sched_attr`` (SCHED_ATTR_SIZE_VER1): size, policy, flags, nice, priority, runtime,
#: deadline, period [ns], util_min, util_max.
_ATTR = struct.Struct("IIQiIQQQII")
SCHED_OTHER = 0
SCHED_BATCH = 3
#: The kernel clamps a custom slice to this range [s].
SLICE_MIN_S, SLICE_MAX_S = 100e-6, 100e-3


def _syscall(number: int, *args: object) -> None:
    libc = ctypes.CDLL(None, use_errno=True)
    if libc.syscall(number, *args) != 0:
        err = ctypes.get_errno()
        raise OSError(err, os.strerror(err))


def thread_ids() -> list[int]:
    """Every thread of this process (``/proc/self/task``), the calling thread first."""
    me = threading.get_native_id()
    try:
        others = sorted(int(t) for t in os.listdir("/proc/self/task") if int(t) != me)
    except OSError:
        others = []
    return [me, *others]


def _each_thread(apply, *args: object, calling: bool = True) -> None:
    """``apply(tid, *args)`` on every thread (``calling=False``: but the calling one). The calling
    thread's error is raised; another thread that ended meanwhile is skipped."""
    first, *others = thread_ids()
    if calling:
        apply(first, *args)
    for tid in others:
        try:
            apply(tid, *args)
        except ProcessLookupError:
            pass


def set_slice(slice_s: float, nice: int, tid: int = 0, policy: int = SCHED_OTHER) -> float:
    """Run a thread (and the threads it starts later) under ``policy`` at ``nice`` with an EEVDF slice
    of ``slice_s``.

    Parameters
    ----------
    slice_s : float
        Requested slice [s], within :data:`SLICE_MIN_S`..:data:`SLICE_MAX_S`.
    nice : int
        Nice value, -20..19 (below the current one needs root or CAP_SYS_NICE).
    tid : int
        The thread (a native thread id); 0 is the calling thread.
    policy : int
        :data:`SCHED_OTHER` or :data:`SCHED_BATCH`.

    Returns
    -------
    float
        The slice the kernel reports back [s]; 0.0 when it ignores the request (a kernel before 6.12).

    Raises
    ------
    OSError
        The system call failed (EPERM for a nice value the process may not take; ENOSYS on a machine
        whose system call number is not known here).
    ValueError
        ``slice_s`` is out of range.
    """
    slice_ns = round(slice_s * 1e9)
    if not round(SLICE_MIN_S * 1e9) <= slice_ns <= round(SLICE_MAX_S * 1e9):
        raise ValueError(f"slice must be {SLICE_MIN_S * 1e6:g} us .. {SLICE_MAX_S * 1e3:g} ms, got {slice_s!r} s")
    numbers = _SYSCALLS.get(platform.machine())
    if numbers is None:
        raise OSError(38, f"sched_setattr: unknown system call number on {platform.machine()}")
    set_nr, get_nr = numbers
    attr = ctypes.create_string_buffer(_ATTR.pack(_ATTR.size, policy, 0, nice, 0, slice_ns, 0, 0, 0, 0))
    _syscall(set_nr, tid, attr, 0)
    back = ctypes.create_string_buffer(_ATTR.size)
    _syscall(get_nr, tid, back, _ATTR.size, 0)
    return _ATTR.unpack(back.raw)[5] * 1e-9


def _rtprio_limit() -> str:
    """This process's soft RLIMIT_RTPRIO, for a refusal message (from ``/proc/self/limits``: no import
    needed, which a process that dropped its privileges may no longer be able to do)."""
    try:
        with open("/proc/self/limits") as f:
            for line in f:
                if line.startswith("Max realtime priority"):
                    return line.split()[3]
    except OSError:
        pass
    return "unknown"


def set_realtime_priority(priority: int, nice: int = 0, slice_s: float = 0.0, batch: bool = False) -> str:
    """Run this process under SCHED_FIFO: the calling thread (the control loop) at ``priority``, every
    other thread it has (Zenoh's, the publisher threads: I/O) one below, so a burst of their work never
    delays a control loop; threads started later inherit their creator's. Where that is refused (or
    ``priority`` is 0), every thread runs under normal scheduling at nice value ``nice`` with a slice
    of ``slice_s`` (0: the kernel's default), as SCHED_BATCH with ``batch`` (lockstep: see the module's
    docstring). Say what happened.

    Raising a priority needs root or CAP_SYS_NICE; a refusal is said and the process runs on with what
    it may take (a slice needs no privilege). Call it after the start-up work, just before the loop
    (see the module's docstring).
    """
    said: list[str] = []
    refused = False
    if priority > 0:
        try:
            os.sched_setscheduler(0, os.SCHED_FIFO, os.sched_param(priority))
            io = max(1, priority - 1)
            _each_thread(os.sched_setscheduler, os.SCHED_FIFO, os.sched_param(io), calling=False)
            return f"SCHED_FIFO priority {priority} (I/O threads {io})"
        except (PermissionError, OSError) as exc:
            said.append(f"SCHED_FIFO {priority} refused: {exc.strerror or exc} [rtprio limit {_rtprio_limit()}; "
                        f"it takes {priority} or CAP_SYS_NICE: docs/sitl.md, 'Without root']")
            refused = True
    if nice != 0:
        try:
            _each_thread(lambda tid, n: os.setpriority(os.PRIO_PROCESS, tid, n), nice)
            said.append(f"nice {nice}")
        except (PermissionError, OSError) as exc:
            said.append(f"nice {nice} refused: {exc.strerror or exc}")
            refused = True
    policy = SCHED_OTHER
    if batch:   # no privilege needed: a process may always give up wake-up preemption (a sandbox may refuse)
        try:
            _each_thread(os.sched_setscheduler, os.SCHED_BATCH, os.sched_param(0))
            policy = SCHED_BATCH
            said.append("SCHED_BATCH")
        except OSError as exc:
            said.append(f"SCHED_BATCH refused: {exc.strerror or exc}")
            refused = True
    if slice_s > 0:
        try:
            now = os.getpriority(os.PRIO_PROCESS, 0)
            got = set_slice(slice_s, now, 0, policy)
            _each_thread(lambda tid: set_slice(slice_s, now, tid, policy), calling=False)
        except (OSError, ValueError) as exc:
            said.append(f"slice {slice_s * 1e3:g} ms refused: {getattr(exc, 'strerror', None) or exc}")
            refused = True
        else:
            said.append(f"slice {got * 1e3:g} ms" if got else "slice ignored by this kernel (needs 6.12)")
            refused = refused or not got
    if not said:
        return "normal scheduling"
    return f"normal scheduling ({', '.join(said)})" if refused else f"normal scheduling, {', '.join(said)}"


def normal_scheduling() -> None:
    """Every thread back to SCHED_OTHER (its nice value unchanged): for a process that is ending, whose
    teardown (the error path, the interpreter's exit: ~25 ms of CPU) must not keep a CPU from the
    real-time loops around it. Never raises."""
    try:
        _each_thread(os.sched_setscheduler, os.SCHED_OTHER, os.sched_param(0))
    except OSError:
        pass


def parse_cpus(text: str) -> frozenset[int]:
    """A CPU list as ``taskset -c`` takes it (``"1"``, ``"0,2-3"``).

    Raises
    ------
    ValueError
        Not such a list, or a CPU this process may not run on (named, with the ones it may).
    """
    cpus: set[int] = set()
    try:
        for part in text.split(","):
            lo, _, hi = part.strip().partition("-")
            a, b = int(lo), int(hi or lo)
            if a < 0 or b < a:
                raise ValueError
            cpus.update(range(a, b + 1))
    except ValueError:
        raise ValueError(f"expected a CPU list such as 1 or 0,2-3, got {text!r}") from None
    allowed = os.sched_getaffinity(0)
    if not cpus <= allowed:
        raise ValueError(f"CPU(s) {sorted(cpus - allowed)} not available: this process may run on {sorted(allowed)}")
    return frozenset(cpus)


def pin_cpus(cpus: frozenset[int] | None) -> str:
    """Run this process (every thread it has, and those it starts later) on ``cpus`` only; None leaves
    it where it is.

    Returns a few words for the process's first log line (empty for None).
    """
    if not cpus:
        return ""
    _each_thread(os.sched_setaffinity, cpus)
    return f", CPU {','.join(map(str, sorted(cpus)))}"


def freeze_heap() -> None:
    """Collect once, then hide every start-up object from the garbage collector (``gc.freeze``).

    A full collection otherwise walks the whole heap (numpy, numba, zenoh: ~120,000 objects, tens of
    milliseconds: enough for a sensor timeout). After the freeze it walks only what the loop
    allocated since. Call it once, before the loop.
    """
    gc.collect()
    gc.freeze()


def sleep_until(t: float, spin_s: float = 0.0) -> None:
    """Sleep to ``t`` [s of ``time.monotonic()``], spinning its last ``spin_s`` [s] (none when late).

    Keep ``spin_s`` short: a spin holds the GIL, and the Zenoh threads wait for it that long.
    """
    wait = t - time.monotonic()
    if wait > spin_s:
        time.sleep(wait - spin_s)
    while time.monotonic() < t:
        pass


def lock_memory() -> str:
    """``mlockall(MCL_CURRENT | MCL_FUTURE)``: no page of this process is ever swapped out or faulted in
    from disk in the control loop. Returns what was done (a refusal, e.g. a low ``RLIMIT_MEMLOCK``, is
    said, not raised: the car still runs)."""
    libc = ctypes.CDLL(None, use_errno=True)
    if libc.mlockall(1 | 2) != 0:   # MCL_CURRENT | MCL_FUTURE
        return f"memory not locked ({os.strerror(ctypes.get_errno())})"
    return "memory locked"
