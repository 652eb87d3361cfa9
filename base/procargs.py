"""The command-line options that the SITL's processes (``firmware``, ``plant``) and their launcher share.

The firmware and the plant live in packages that may not import each other, so the options both
take, and the argument types of the scheduling options, are defined once here.
"""
from __future__ import annotations

import argparse

from base.realtime import SLICE_MAX_S, SLICE_MIN_S, parse_cpus

def nice_value(text: str) -> int:
    """``--nice``: an int in -20..19."""
    try:
        n = int(text)
    except ValueError:
        n = None
    if n is None or not -20 <= n <= 19:
        raise argparse.ArgumentTypeError(f"expected an integer nice value in -20..19, got {text!r}")
    return n


def slice_us(text: str) -> float:
    """``--slice-us``: a scheduling slice in microseconds, 0 (the kernel's) or the range the kernel takes."""
    lo, hi = round(SLICE_MIN_S * 1e6), round(SLICE_MAX_S * 1e6)
    try:
        v = float(text)
    except ValueError:
        raise argparse.ArgumentTypeError(f"expected a slice in microseconds, got {text!r}") from None
    if v != 0 and not lo <= v <= hi:
        raise argparse.ArgumentTypeError(f"a slice is 0 (the kernel's) or {lo}..{hi} us, got {text}")
    return v


def cpu_list(text: str) -> frozenset[int]:
    """``--cpus``, ``--firmware-cpus``, ``--plant-cpus``: a CPU list this process may run on."""
    try:
        return parse_cpus(text)
    except ValueError as exc:
        raise argparse.ArgumentTypeError(str(exc)) from None


def add_process_arguments(p: argparse.ArgumentParser, *, lockstep_timeout_s: float) -> None:
    """The command-line options every SITL process (``firmware``, ``plant``) takes, defined once."""
    p.add_argument("--scenario", required=True, help="scenario YAML")
    p.add_argument("--lockstep", action="store_true", help="lockstep: deterministic, the plant paces the run")
    p.add_argument("--bus", default=None, metavar="INTERFACE[:CHANNEL]", help="CAN bus (default: scenario's can block)")
    p.add_argument("--duration", type=float, default=None, help="override the scenario's duration [s]")
    p.add_argument("--seed", type=int, default=None, help="override the scenario's seed")
    p.add_argument("--speed", type=float, default=1.0, help="real-time mode: run this many times faster than real time")
    p.add_argument("--lockstep-timeout", type=float, default=lockstep_timeout_s,
                   help="lockstep: longest wait for the other side [s]")
    p.add_argument("--ready-timeout", type=float, default=60.0, help="start-up: longest wait for the peers [s]")
    p.add_argument("--zenoh-listen", action="append", default=None, metavar="ENDPOINT")
    p.add_argument("--zenoh-connect", action="append", default=None, metavar="ENDPOINT")
    p.add_argument("--no-zenoh", action="store_true", help="no Zenoh (a firmware then hears no one)")
    p.add_argument("--rt-priority", type=int, default=0, metavar="N",
                   help="run the loop under SCHED_FIFO priority N (1-99; needs root), set after the start-up, "
                        "its I/O threads (Zenoh) at N-1; 0: normal scheduling")
    p.add_argument("--nice", type=nice_value, default=0, metavar="N",
                   help="normal scheduling: run at this nice value, -20..19 (below 0 needs root; refused, "
                        "the process says so and runs at 0)")
    p.add_argument("--slice-us", type=slice_us, default=0.0, metavar="US",
                   help="normal scheduling: ask the kernel (EEVDF, Linux 6.12+) for this scheduling slice, "
                        "100..100000 us, so the loop preempts longer-running processes when it wakes; "
                        "0 (default): the kernel's own")
    p.add_argument("--batch", action="store_true",
                   help="normal scheduling as SCHED_BATCH: waking does not preempt a running process (for "
                        "lockstep, where throughput is all that counts; the sitl launcher sets it there)")
    p.add_argument("--cpus", type=cpu_list, default=None, metavar="LIST",
                   help="run on these CPUs only, as taskset -c takes them (e.g. 1 or 0,2-3); default: any")
    p.add_argument("--wait-peer", action="append", default=None, metavar="NAME",
                   help="also wait for this liveliness token (e.g. recorder) before starting")
