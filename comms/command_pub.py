"""The remote's fleet commands: ARM, STOP, KILL to one car or to all, a heartbeat, and the cars' acks.

The commands are signed with the remote's Ed25519 key (like the reference) on
``dualbeacon/<fleet>/command/<robot|all>``. A heartbeat (:attr:`CommandKind.HEARTBEAT` to all) goes every
:data:`HEARTBEAT_S`: the cars' dead-man (``limits.remote_timeout_s``) stops them when it stays silent.
Acks (:class:`comms.messages.CommandAck`) are collected and, when verifiable, checked.
"""
from __future__ import annotations

import contextlib
import threading
import time
from typing import Any, Callable

from base.errors import BeaconRejected
from comms import messages as msg
from comms.messages import Command, CommandAck, CommandKind

#: Heartbeat period [s] (a dead-man of 0.5 s or more tolerates one lost heartbeat).
HEARTBEAT_S = 0.2
NAMES = {"arm": CommandKind.ARM, "stop": CommandKind.STOP, "kill": CommandKind.KILL}


class CommandPublisher:
    """Puts signed commands on an open Zenoh session and listens to the acks.

    Parameters
    ----------
    session : zenoh.Session
        The remote's session (not owned).
    fleet : str
    guard : comms.auth.Guard or None
        Signs each command (None: unsigned, ``--insecure``); verifies the acks when it can.
    on_ack : callable, optional
        Called with each accepted :class:`CommandAck` (on Zenoh's thread).
    """

    def __init__(self, session: Any, fleet: str, guard: Any = None,
                 on_ack: Callable[[CommandAck], None] | None = None) -> None:
        self.session, self.fleet, self.guard, self.on_ack = session, fleet, guard, on_ack
        self.seq = 0
        self.sent = 0
        self.acks: list[CommandAck] = []
        self.ack_rejected = 0
        self._lock = threading.Lock()
        self._pubs: dict[str, Any] = {}
        self._stop = threading.Event()
        self._hb: threading.Thread | None = None
        self._sub = session.declare_subscriber(msg.ack_wildcard(fleet), self._on_ack)

    def send(self, command: CommandKind | str, target: str = msg.ALL, timestamp_s: float | None = None,
             seq: int | None = None) -> Command:
        """Put one command (``timestamp_s`` default: wall clock now; ``seq`` default: the next)."""
        kind = NAMES[command] if isinstance(command, str) else CommandKind(command)
        key = msg.command_key(self.fleet, target)
        with self._lock:
            if seq is None:
                seq, self.seq = self.seq, self.seq + 1
            cmd = Command(time.time() if timestamp_s is None else float(timestamp_s), seq, kind, target)
            payload = msg.encode_command(cmd)
            if self.guard is not None:
                payload = self.guard.sign(key, payload)
            pub = self._pubs.get(key)
            if pub is None:
                pub = self._pubs[key] = self.session.declare_publisher(key)
            pub.put(payload)
            self.sent += 1
        return cmd

    def start_heartbeat(self, period_s: float = HEARTBEAT_S) -> None:
        """Send a heartbeat to all every ``period_s`` [s] from a daemon thread, until :meth:`close`."""
        def beat() -> None:
            while not self._stop.wait(period_s):
                with contextlib.suppress(Exception):
                    self.send(CommandKind.HEARTBEAT)

        with contextlib.suppress(Exception):
            self.send(CommandKind.HEARTBEAT)
        self._hb = threading.Thread(target=beat, name="remote-heartbeat", daemon=True)
        self._hb.start()

    def _on_ack(self, sample: Any) -> None:
        try:
            key = str(sample.key_expr)
            payload = sample.payload.to_bytes()
            if self.guard is not None and self.guard.verifier is not None:
                payload = self.guard.open(key, payload)
            elif len(payload) > msg.COMMAND_ACK_STRUCT.size:   # signed, but this remote verifies no car
                payload = payload[:msg.COMMAND_ACK_STRUCT.size]
            ack = msg.decode_command_ack(payload, key)
        except (BeaconRejected, Exception):  # noqa: BLE001 - counted, never raised on Zenoh's thread
            self.ack_rejected += 1
            return
        self.acks.append(ack)
        if self.on_ack is not None:
            with contextlib.suppress(Exception):
                self.on_ack(ack)

    def close(self) -> None:
        """Stop the heartbeat and undeclare (the session stays open)."""
        self._stop.set()
        if self._hb is not None:
            self._hb.join(timeout=1.0)
        for ent in [self._sub, *self._pubs.values()]:
            with contextlib.suppress(Exception):
                ent.undeclare()


def run_script(pub: CommandPublisher, commands: list[tuple[float, str, str]], t0_monotonic: float,
               stop: threading.Event) -> None:
    """Real time: send each scripted (t_s, command, target) at ``t0_monotonic + t_s``."""
    for t_s, what, target in commands:
        if stop.wait(max(0.0, t0_monotonic + t_s - time.monotonic())):
            return
        pub.send(what, target)


def send_schedule(pub: CommandPublisher, commands: list[tuple[float, str, str]]) -> None:
    """Lockstep: every scripted command stamped in simulated time with a fixed seq (its index), so the
    cars keep each once however often it is sent again."""
    for i, (t_s, what, target) in enumerate(commands):
        pub.send(what, target, timestamp_s=t_s, seq=i)
