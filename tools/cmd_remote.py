"""``dualbeacon remote``: publish the remote-control reference over Zenoh.

Scripted (the scenario's profile: an update on every speed change and a jittered keep-alive every
0.2-0.5 s from a seeded RNG), lockstep (the whole schedule ahead, stamped in simulated time), or
interactive from the keyboard (``+`` / ``-`` speed up / down by 0.1 m/s, space or ``s`` stop,
``q`` quit; ``a`` ARM, ``h`` STOP (hold), ``k`` KILL, to ``--target``), or from a gamepad
(``--gamepad``: :mod:`tools.gamepad`). The reference itself is :mod:`comms.remote`.

Fleet commands (:mod:`comms.command_pub`): the scenario's ``remote.commands`` are sent at their time
(real time) or ahead, stamped in simulated time (lockstep); ``--command`` sends one and exits. A
heartbeat goes to all every 0.2 s while the remote runs (the cars' dead-man); the cars' acks are
printed, a refused ARM with its reason.
"""
from __future__ import annotations

import argparse
import contextlib
import os
import random
import select
import signal
import sys
import threading
import time
from collections.abc import Iterator

from comms import messages as msg
from comms import security
from comms.command_pub import CommandPublisher, run_script, send_schedule
from comms.remote import KEEPALIVE_S, ReferencePublisher, ReferenceScript, run_lockstep, run_scripted
from comms.session import ZenohConfig, wait_for_token
from base.config import load_scenario

#: Speed step of the interactive remote [m/s].
SPEED_STEP_M_S = 0.1
#: How long ``--wait-peer`` waits for its peer's liveliness token [s].
WAIT_PEER_S = 120.0


def add_arguments(parser: argparse.ArgumentParser) -> None:
    """Arguments of ``dualbeacon remote``."""
    parser.add_argument("--scenario", required=True, help="scenario YAML (reference, fleet, zenoh block)")
    parser.add_argument("--interactive", action="store_true",
                        help="drive from the keyboard: + / - speed, space or s stop, q quit")
    parser.add_argument("--zenoh-listen", action="append", default=None, metavar="ENDPOINT",
                        help="listen endpoint, e.g. tcp/127.0.0.1:7600 (repeatable; default: scenario's)")
    parser.add_argument("--zenoh-connect", action="append", default=None, metavar="ENDPOINT",
                        help="connect endpoint (repeatable; default: scenario's)")
    parser.add_argument("--zenoh-mode", choices=("peer", "client"), default=None, help="default: scenario's or peer")
    parser.add_argument("--fleet", default=None, help="fleet name (default: scenario's)")
    parser.add_argument("--duration", type=float, default=None, help="scripted run length [s] (default: scenario's)")
    parser.add_argument("--seed", type=int, default=None, help="keep-alive jitter seed (default: scenario's)")
    parser.add_argument("--lockstep", action="store_true",
                        help="lockstep SITL: send the whole schedule ahead, stamped in simulated time, and again "
                             "whenever a car appears; run until stopped")
    parser.add_argument("--wait-peer", default=None, metavar="NAME",
                        help="start the scripted profile when this liveliness token appears (the SITL passes "
                             "'plant': t = 0 is the plant's step 0)")
    security.add_arguments(parser)   # --keys DIR | --insecure
    parser.add_argument("--gamepad", action="store_true", help="drive from a gamepad (evdev): stick = speed, "
                        "A arm, B stop, Y kill, START quit")
    parser.add_argument("--gamepad-device", default=None, metavar="PATH", help="e.g. /dev/input/event5 "
                        "(default: the first gamepad)")
    parser.add_argument("--command", choices=("arm", "stop", "kill"), default=None,
                        help="send this one fleet command to --target and exit")
    parser.add_argument("--target", default=msg.ALL, help="the car the keyboard, gamepad or --command "
                                                          "commands (default: all)")
    parser.add_argument("--start-delay", type=float, default=0.0,
                        help="wait this long [s] after the session opens before t = 0 (lets peers connect)")


@contextlib.contextmanager
def _raw_stdin() -> Iterator[None]:
    """Terminal in cbreak mode when stdin is a tty; otherwise nothing."""
    if not sys.stdin.isatty():
        yield
        return
    import termios
    import tty

    fd = sys.stdin.fileno()
    old = termios.tcgetattr(fd)
    try:
        tty.setcbreak(fd)
        yield
    finally:
        termios.tcsetattr(fd, termios.TCSADRAIN, old)


def apply_key(key: str, v_m_s: float, v_max_m_s: float) -> tuple[float, bool]:
    """Pure keyboard handling: (new speed [m/s], quit?)."""
    if key == "+" or key == "=":
        return min(v_m_s + SPEED_STEP_M_S, v_max_m_s), False
    if key == "-" or key == "_":
        return max(v_m_s - SPEED_STEP_M_S, -v_max_m_s), False
    if key in (" ", "s", "S"):
        return 0.0, False
    if key in ("q", "Q", "\x04"):
        return v_m_s, True
    return v_m_s, False


#: Keyboard keys of the fleet commands.
KEY_COMMANDS = {"a": "arm", "h": "stop", "k": "kill"}


def print_ack(ack: msg.CommandAck) -> None:
    what = "accepted" if ack.accepted else f"REFUSED: {ack.reason}"
    print(f"remote: {ack.robot_id}: {ack.command.name} (seq {ack.command_seq}) {what}", file=sys.stderr, flush=True)


def run_gamepad(pub: ReferencePublisher, cmds: CommandPublisher, dev: object, v_max_m_s: float, seed: int,
                target: str) -> int:
    """Gamepad remote: stick = speed, buttons = commands (:func:`tools.gamepad.map_event`)."""
    from tools.gamepad import axis_of, map_event

    rng = random.Random(seed)
    axis = axis_of(dev)
    x, v = 0.0, 0.0
    t_last = time.monotonic()
    pub.send(x, v)
    next_keepalive = t_last + rng.uniform(*KEEPALIVE_S)
    fd = dev.fileno()  # type: ignore[attr-defined]
    while True:
        ready, _, _ = select.select([fd], [], [], max(0.0, next_keepalive - time.monotonic()))
        now = time.monotonic()
        x += v * (now - t_last)
        t_last = now
        if ready:
            for ev in dev.read():  # type: ignore[attr-defined]
                v_new, command, quit_ = map_event(ev.type, ev.code, ev.value, v, v_max_m_s, axis)
                if command is not None:
                    cmds.send(command, target)
                if quit_:
                    pub.send(x, 0.0)
                    return pub.sent
                if v_new != v:
                    v = v_new
                    pub.send(x, v)
                    next_keepalive = now + rng.uniform(*KEEPALIVE_S)
        if now >= next_keepalive:
            pub.send(x, v)
            next_keepalive = now + rng.uniform(*KEEPALIVE_S)


def run_interactive(pub: ReferencePublisher, v_max_m_s: float, seed: int,
                    cmds: CommandPublisher | None = None, target: str = msg.ALL) -> int:
    """Keyboard remote; integrates its own position. Returns the number of updates sent."""
    rng = random.Random(seed)
    x, v = 0.0, 0.0
    t_last = time.monotonic()
    pub.send(x, v)
    next_keepalive = t_last + rng.uniform(*KEEPALIVE_S)
    fd = sys.stdin.fileno()
    with _raw_stdin():
        while True:
            timeout = max(0.0, next_keepalive - time.monotonic())
            ready, _, _ = select.select([fd], [], [], timeout)
            now = time.monotonic()
            x += v * (now - t_last)
            t_last = now
            quit_ = False
            if ready:
                data = os.read(fd, 64).decode("utf-8", "replace")
                if not data:  # EOF
                    quit_ = True
                for ch in data:
                    if cmds is not None and ch in KEY_COMMANDS:
                        cmds.send(KEY_COMMANDS[ch], target)
                    v_new, q = apply_key(ch, v, v_max_m_s)
                    quit_ = quit_ or q
                    if v_new != v:
                        v = round(v_new, 10)
                        pub.send(x, v)
                        next_keepalive = now + rng.uniform(*KEEPALIVE_S)
                    if q:
                        break
            if quit_:
                pub.send(x, 0.0)  # leave the fleet stopped, not coasting
                return pub.sent
            if now >= next_keepalive:
                pub.send(x, v)
                next_keepalive = now + rng.uniform(*KEEPALIVE_S)


def main(args: argparse.Namespace) -> int:
    """Run ``dualbeacon remote``. Returns the exit status (0)."""
    sc = load_scenario(args.scenario)
    fleet = args.fleet or sc.fleet
    cfg = ZenohConfig.from_dict(sc.zenoh or {}, listen=args.zenoh_listen, connect=args.zenoh_connect,
                                mode=args.zenoh_mode)
    seed = args.seed if args.seed is not None else int(sc.seed or 0)
    duration = args.duration if args.duration is not None else float(sc.duration_s)
    script = ReferenceScript(sc.reference.velocity, sc.reference.x0_m)
    # TLS and the ACL on the session; references signed with the remote's Ed25519 key
    sec = security.for_process(args, sc, "remote", [], fleet=fleet, who="remote")
    pub = ReferencePublisher(sec.apply(cfg) if sec else cfg, fleet, guard=sec.guard if sec else None)
    cmds = CommandPublisher(pub.session, fleet, sec.guard if sec else None, on_ack=print_ack)
    script_cmds = [(c.t_s, c.command, c.target) for c in sc.remote_commands]
    done = threading.Event()
    alive_sub = None
    try:
        if args.command:
            time.sleep(max(0.3, args.start_delay))   # let the session find its peers
            cmds.send(args.command, args.target)
            time.sleep(0.3)                          # and hear their acks
            return 0
        dev = None
        if args.gamepad:
            from tools.gamepad import open_device
            dev = open_device(args.gamepad_device)
        if args.wait_peer and not args.lockstep:
            wait_for_token(pub.session, msg.alive_key(fleet, args.wait_peer), WAIT_PEER_S)
        if args.start_delay > 0:
            time.sleep(args.start_delay)
        if args.lockstep:
            stop = threading.Event()
            for sig in (signal.SIGINT, signal.SIGTERM):
                signal.signal(sig, lambda *_: stop.set())
            if script_cmds:   # ahead, stamped in simulated time, again whenever a car appears
                alive_sub = resend_on_alive(pub, cmds, fleet, script_cmds)
            run_lockstep(pub, script, duration, fleet, stop)
            return 0
        cmds.start_heartbeat()
        if args.gamepad:
            run_gamepad(pub, cmds, dev, float(sc.limits.v_max_m_s), seed, args.target)
        elif args.interactive:
            run_interactive(pub, float(sc.limits.v_max_m_s), seed, cmds, args.target)
        else:
            threading.Thread(target=run_script, args=(cmds, script_cmds, time.monotonic(), done), daemon=True,
                             name="remote-commands").start()
            run_scripted(pub, script, duration, seed)
            time.sleep(0.05)  # let the last update leave before the session closes
    finally:
        done.set()
        if alive_sub is not None:
            with contextlib.suppress(Exception):
                alive_sub.undeclare()
        cmds.close()
        pub.close()
    return 0


def resend_on_alive(pub: ReferencePublisher, cmds: CommandPublisher, fleet: str,
                    script_cmds: list[tuple[float, str, str]]) -> object:
    """Lockstep: send the command schedule now and whenever a liveliness token appears (as the reference).
    Returns the liveliness subscriber (undeclare it: its callback thread keeps the process alive)."""
    import zenoh

    def on_alive(sample: object) -> None:
        if getattr(sample, "kind", None) == zenoh.SampleKind.PUT:
            with contextlib.suppress(Exception):
                send_schedule(cmds, script_cmds)

    send_schedule(cmds, script_cmds)
    return pub.session.liveliness().declare_subscriber(msg.alive_wildcard(fleet), on_alive, history=True)
