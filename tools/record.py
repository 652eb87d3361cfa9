"""``dualbeacon record``: tap the CAN bus and Zenoh, write one MCAP file, lose nothing.

The command wires the parts of :mod:`tools.recorder` together: a
:class:`~tools.recorder.recorder.Recorder` writing to the file
:func:`~tools.recorder.output.open_recording` opened, fed by a
:class:`~tools.recorder.can_tap.CanTap`, a
:class:`~tools.recorder.zenoh_tap.ZenohTap` and a
:class:`~tools.recorder.viz_timer.VizTimer`; at the end it writes and prints
the loss summary (:mod:`tools.recorder.loss`).
"""
from __future__ import annotations

import argparse
import os
import signal
import time
from typing import Any

from base.errors import ConfigError, EnvironmentUnavailable
from comms import security
from tools.recorder.can_tap import CAN_POLL_S, CanTap
from tools.recorder.loss import print_loss_summary
from tools.recorder.output import RecordingInfo, open_recording
from tools.recorder.recorder import Recorder
from tools.recorder.viz_timer import VizTimer
from tools.recorder.zenoh_tap import ZENOH_POLL_S, ZenohTap

__all__ = ["add_arguments", "main"]


def add_arguments(parser: argparse.ArgumentParser) -> None:
    parser.add_argument("--scenario", metavar="S.yaml", help="scenario: robot ids/node ids, fleet, can and zenoh blocks")
    parser.add_argument("--out", required=True, metavar="run.mcap")
    parser.add_argument("--bus", metavar="INTERFACE[:CHANNEL]", help="CAN bus to tap (default: the scenario's can block)")
    parser.add_argument("--no-can", action="store_true", help="do not tap CAN")
    parser.add_argument("--can-poll-ms", type=float, default=CAN_POLL_S * 1e3, metavar="MS",
                        help="batch CAN receive: drain the socket, then sleep MS (default %(default)g; a frame's "
                             "log time stays the interface's receive time); 0 wakes per frame")
    parser.add_argument("--zenoh-connect", action="append", default=None, metavar="ENDPOINT",
                        help="Zenoh endpoint to connect to, e.g. tcp/127.0.0.1:7501 (repeatable)")
    parser.add_argument("--zenoh-listen", action="append", default=None, metavar="ENDPOINT")
    parser.add_argument("--no-zenoh", action="store_true", help="do not subscribe to Zenoh")
    security.add_arguments(parser)   # --keys DIR | --insecure
    parser.add_argument("--zenoh-poll-ms", type=float, default=ZENOH_POLL_S * 1e3, metavar="MS",
                        help="batch Zenoh samples the same way (default %(default)g; a sample's log time stays its "
                             "receive time); 0 handles each in Zenoh's callback")
    parser.add_argument("--fleet", help="fleet name (default: the scenario's, else fleet0)")
    parser.add_argument("--duration", type=float, default=None, metavar="S", help="stop after S seconds")
    parser.add_argument("--rt-priority", type=int, default=0, metavar="N",
                        help="run under SCHED_FIFO priority N (needs root): below the control processes, above "
                             "everything else, so a busy machine does not make the recorder drop frames")
    parser.add_argument("--nice", type=_niceness, default=0, metavar="N",
                        help="lower this process's CPU priority by N (os.nice): on a busy machine the control "
                             "processes then run first, and the recorder catches up from its socket buffers")
    parser.add_argument("--batch", action="store_true",
                        help="run as SCHED_BATCH: waking does not preempt a running process (lockstep: the sitl "
                             "launcher sets it there, as for the plant and the firmwares)")
    parser.add_argument("--run-duration", type=float, default=None, metavar="S",
                        help="the run's --duration override, kept in the log's scenario metadata")
    parser.add_argument("--run-seed", type=int, default=None, metavar="N",
                        help="the run's --seed override, kept in the log's scenario metadata")
    parser.add_argument("--run-mode", choices=("lockstep", "realtime"), default=None,
                        help="how the run was stepped, kept in the log's recording metadata")
    parser.add_argument("--foxglove-ws", type=int, default=None, metavar="PORT",
                        help="also serve the messages live to Foxglove on ws://127.0.0.1:PORT (needs foxglove-sdk)")


def _niceness(text: str) -> int:
    """``--nice``: 0..19 (a process may lower its own priority, not raise it)."""
    try:
        n = int(text)
    except ValueError:
        raise argparse.ArgumentTypeError(f"expected an integer 0..19, got {text!r}") from None
    if not 0 <= n <= 19:
        raise argparse.ArgumentTypeError(f"expected an integer 0..19, got {n}")
    return n


def _secure(args: argparse.Namespace, zcfg: Any, scen: Any, fleet: str, rec: Recorder, log: Any) -> Any:
    """TLS and the ACL on the recorder's session; its Recorder verifies what it logs and counts the rest.

    Raises
    ------
    ConfigError
        ``--keys`` without a ``--scenario`` (the ACL comes from its graph), or a bad key file.
    """
    keys_dir = getattr(args, "keys", None)
    if keys_dir and scen is None:
        raise ConfigError("command line", "--keys", "a --scenario too (the ACL comes from its graph)")
    why = (("--insecure" if getattr(args, "insecure", False) else "no --scenario") if scen is None
           else security.insecure_reason(args, scen))
    sec = None if scen is None else security.for_process(
        args, scen, "recorder", [f"car-{r}" for r in scen.robot_ids] + ["remote"], signs=False, fleet=fleet,
        who="dualbeacon record")
    if sec is not None:
        zcfg, rec.guard = sec.apply(zcfg), sec.guard
    # what made the run unsecured, when it was: --insecure, the scenario's security.insecure, or no keys
    log.metadata("security", {"secured": str(sec is not None).lower(), "keys": keys_dir or "",
                              "insecure_because": why or ""})
    return zcfg


def main(args: argparse.Namespace) -> int:
    robots: dict[int, str] = {}
    offsets: dict[str, float] = {}
    order: list[str] = []
    fleet = args.fleet or "fleet0"
    can_block: dict[str, Any] = {}
    zenoh_block: dict[str, Any] = {}
    scen = None
    if args.scenario:
        from base.config import load_scenario

        scen = load_scenario(args.scenario).with_overrides(args.run_duration, args.run_seed)
        robots = {r.node_id: r.id for r in scen.robots}
        offsets = {r.id: r.offset_m for r in scen.robots}
        order = [r.id for r in scen.robots]
        fleet = args.fleet or scen.fleet
        can_block, zenoh_block = dict(scen.can), dict(scen.zenoh)
    info = RecordingInfo(fleet, robots, args.scenario or "", args.run_mode or "unknown", scen)

    stop: dict[str, int | None] = {"sig": None}

    def on_signal(signum: int, _frame: Any) -> None:
        stop["sig"] = signum

    old = {s: signal.signal(s, on_signal) for s in (signal.SIGINT, signal.SIGTERM)}
    if args.nice:
        os.nice(args.nice)
    if args.rt_priority or args.batch:
        from base.realtime import set_realtime_priority

        print(f"dualbeacon record: {set_realtime_priority(args.rt_priority, batch=args.batch)}", flush=True)
    live = None
    if args.foxglove_ws is not None:
        from tools.foxglove import LiveView

        try:
            live = LiveView(port=args.foxglove_ws)
        except ImportError as exc:
            raise EnvironmentUnavailable(f"--foxglove-ws needs foxglove-sdk (pip install -e '.[live]'): {exc}") from exc
        print(f"dualbeacon record: live view on ws://127.0.0.1:{live.port}", flush=True)
    log = open_recording(args.out, info, live)
    rec = Recorder(log, robots, offsets, order)
    can_tap = zen_tap = None
    viz = VizTimer(rec)
    try:
        if not args.no_can:
            from hal.bus import CanConfig, open_bus

            cfg = CanConfig.resolve(can_block or None, args.scenario or "<record>", args.bus)
            can_tap = CanTap(open_bus(cfg), rec, poll_s=max(0.0, args.can_poll_ms) / 1e3)
            can_tap.start()
        if not args.no_zenoh:
            from comms.session import ZenohConfig, open_session

            zcfg = ZenohConfig.from_dict(zenoh_block, connect=args.zenoh_connect, listen=args.zenoh_listen)
            zcfg = _secure(args, zcfg, scen, fleet, rec, log)
            zen_tap = ZenohTap(open_session(zcfg), fleet, rec, poll_s=max(0.0, args.zenoh_poll_ms) / 1e3)
        viz.start()
        where = []
        if can_tap:
            where.append(f"CAN {can_tap.bus.interface}:{can_tap.bus.channel}")
        if zen_tap:
            where.append(f"Zenoh {zen_tap.key}")
        print(f"dualbeacon record: recording {' + '.join(where) or 'nothing'} to {args.out}", flush=True)
        t_end = time.monotonic() + args.duration if args.duration else None
        while stop["sig"] is None and (t_end is None or time.monotonic() < t_end):
            time.sleep(0.05)
    finally:
        viz.stop()
        if zen_tap:
            zen_tap.stop()
        if can_tap:
            can_tap.stop()
        summary = rec.finish()
        rec.log.close()
        for s, h in old.items():
            signal.signal(s, h)
    print_loss_summary(summary, args.out)
    return 0
