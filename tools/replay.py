"""``dualbeacon replay``: play a log's CAN frames back onto a bus, like ``canplayer``.

``dualbeacon replay LOG.mcap --bus INTERFACE[:CHANNEL] [--speed F]`` sends
every raw frame of the log's ``dualbeacon.CanFrame`` channels (``/can/*``) in
log order, keeping the original spacing of their receive timestamps divided by
``--speed`` (``--speed 0``: as fast as possible). Error frames are counted and
skipped (a controller cannot transmit them).

``dualbeacon replay LOG.mcap --resim [--robot ID] [--json]`` re-runs each
car's firmware shell on the logged sensor frames and compares its motor
commands with the logged ones (:func:`resim`, :mod:`tools.resim`): exact for
a lockstep log, statistics for a real-time one.
"""
from __future__ import annotations

import argparse
import sys
import time
from dataclasses import dataclass
from typing import Any, Callable, Iterable, Iterator

from hal.frames import Frame
from tools.cmd_log import iter_can_frames, logged_frame
from base.errors import ConfigError, LogError


@dataclass
class ReplayStats:
    """What :func:`play` did."""

    sent: int = 0
    skipped_error_frames: int = 0
    log_span_s: float = 0.0     #: first to last frame in the log, s
    wall_s: float = 0.0         #: how long the replay took, s
    max_late_s: float = 0.0     #: worst lateness of a send against its schedule, s


def parse_bus(spec: str) -> tuple[str, str | None]:
    """Split ``INTERFACE[:CHANNEL]`` (e.g. ``virtual:replay``, ``socketcan:vcan0``, ``auto``).

    Raises
    ------
    ConfigError
        For an empty interface.
    """
    iface, _, chan = spec.partition(":")
    if not iface:
        raise ConfigError("--bus", "bus", "INTERFACE[:CHANNEL], e.g. socketcan:vcan0 or virtual:replay", spec)
    return iface, chan or None


def open_sender(spec: str) -> tuple[Callable[[Frame], None], Callable[[], None], str]:
    """Open the target bus through the HAL: the one place replay touches a bus.

    Returns
    -------
    (send, close, description)
    """
    from hal.bus import CanConfig, open_bus

    iface, chan = parse_bus(spec)
    bus = open_bus(CanConfig(interface=iface, channel=chan))
    return bus.send, bus.close, f"{bus.interface}:{bus.channel}"


def logged_frames(path: str) -> Iterator[tuple[float, Frame]]:
    """Yield ``(timestamp_s, Frame)`` for every raw CAN frame of the log, in log order.

    ``timestamp_s`` is the frame's receive time (the log time when absent), s.
    """
    for _topic, log_time_ns, d in iter_can_frames(path):
        f = logged_frame(d, log_time_ns)
        yield f.timestamp_s, f


def _sleep_until(deadline: float, clock: Callable[[], float]) -> None:
    while True:
        left = deadline - clock()
        if left <= 0:
            return
        # sleep to 1 ms before, then spin with sleep(0), which releases the GIL to other threads
        time.sleep(left - 0.001 if left > 0.0015 else 0)


def play(frames: Iterable[tuple[float, Frame]], send: Callable[[Frame], None], speed: float = 1.0,
         clock: Callable[[], float] = time.perf_counter) -> ReplayStats:
    """Send frames at their logged relative times divided by ``speed``.

    Parameters
    ----------
    frames : iterable of (float, Frame)
        ``(timestamp_s, frame)`` in send order.
    send : callable
        Sends one frame.
    speed : float, optional
        Time scale (2 = twice as fast); <= 0 sends as fast as possible.
    clock : callable, optional
        Monotonic clock, s.

    Returns
    -------
    ReplayStats
    """
    st = ReplayStats()
    t0_log: float | None = None
    t0_wall = clock()
    last_ts = 0.0
    for ts, frame in frames:
        if t0_log is None:
            t0_log, t0_wall = ts, clock()
        last_ts = ts
        if frame.is_error_frame:
            st.skipped_error_frames += 1
            continue
        if speed > 0:
            due = t0_wall + (ts - t0_log) / speed
            _sleep_until(due, clock)
            late = clock() - due
            if late > st.max_late_s:
                st.max_late_s = late
        send(frame)
        st.sent += 1
    st.wall_s = clock() - t0_wall
    st.log_span_s = (last_ts - t0_log) if t0_log is not None else 0.0
    return st


def resim(log_path: str, robot: str | None = None, as_json: bool = False, out: Any = None,
          keys_dir: str | None = None) -> int:
    """Re-run each car's firmware on the logged sensor frames and compare its motor commands.

    The work is in :mod:`tools.resim`; this prints its table (or JSON) and picks the exit code.

    Parameters
    ----------
    log_path : str
        A ``run.mcap`` from ``dualbeacon sitl``.
    robot : str, optional
        Only this car (default: every car of the logged scenario).
    as_json : bool, optional
        Print one JSON document instead of the table.
    out : file, optional
        Where to print (default stdout).
    keys_dir : str, optional
        The run's key directory, to verify the logged tags (default: the one the log names, else
        ``keys/`` beside it).

    Returns
    -------
    int
        0 when every command is identical (lockstep log) or for any real-time log
        (exact agreement is not expected there); 1 on a mismatch in a lockstep log, or a logged tag
        that does not verify.

    Raises
    ------
    LogError
        Missing or unreadable log, no scenario metadata, no raw CAN frames, unknown robot.
    """
    import json

    from tools.resim import format_report, report_json, resim_log

    out = out or sys.stdout
    rep = resim_log(log_path, robot, keys_dir)
    if as_json:
        print(json.dumps(report_json(rep), indent=2), file=out)
    else:
        print(format_report(rep), file=out)
    return 0 if rep.ok() else 1


# --------------------------------------------------------------------------- CLI
def add_arguments(parser: argparse.ArgumentParser) -> None:
    parser.add_argument("log", metavar="LOG.mcap")
    parser.add_argument("--bus", metavar="INTERFACE[:CHANNEL]",
                        help="target bus, e.g. socketcan:vcan0, virtual:replay, udp_multicast (only in a private netns)")
    parser.add_argument("--speed", type=float, default=1.0,
                        help="time scale: 1 = original timing, 10 = ten times faster, 0 = as fast as possible")
    parser.add_argument("--resim", action="store_true",
                        help="re-run each car's firmware on the logged sensor frames and compare its motor "
                             "commands with the logged ones (exact for a lockstep log)")
    parser.add_argument("--robot", metavar="ID", default=None, help="--resim: only this car")
    parser.add_argument("--json", action="store_true", help="--resim: print a JSON report instead of the table")
    parser.add_argument("--keys", metavar="DIR", default=None,
                        help="--resim: the run's key directory, to verify the logged beacons' and references' tags "
                             "(default: the one the log names, else keys/ beside it)")


def main(args: argparse.Namespace) -> int:
    if args.resim:
        return resim(args.log, robot=args.robot, as_json=args.json, keys_dir=args.keys)
    if not args.bus:
        raise ConfigError("--bus", "bus", "INTERFACE[:CHANNEL] (or --resim)")
    frames = logged_frames(args.log)
    first = next(frames, None)  # fail on a bad log before opening the bus
    if first is None:
        raise LogError(f"{args.log}: no raw CAN frames (no dualbeacon.CanFrame channel)")
    send, close, where = open_sender(args.bus)

    def all_frames() -> Iterator[tuple[float, Frame]]:
        yield first
        yield from frames

    try:
        st = play(all_frames(), send, args.speed)
    finally:
        close()
    print(f"replayed {st.sent} frames onto {where} in {st.wall_s:.3f} s (log span {st.log_span_s:.3f} s, "
          f"speed {args.speed:g}, worst lateness {st.max_late_s * 1e3:.2f} ms"
          + (f", {st.skipped_error_frames} error frames skipped" if st.skipped_error_frames else "") + ")")
    return 0
