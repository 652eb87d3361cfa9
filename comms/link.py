"""One car's Zenoh I/O: beacons out and in, the reference in, telemetry out, presence.

Nothing here runs on the control thread except cheap, lock-protected
copies:

- :meth:`BeaconLink.publish_beacon` encodes the beacon (one ``struct`` pack,
  ~0.3 us) and :meth:`BeaconLink.publish_telemetry` takes the telemetry
  object; both append to bounded queues (drop-oldest, counted), wake the
  publisher thread and return at once. That thread encodes the telemetry and
  ``put``s everything.
- Received samples are handled by Zenoh's callback threads: validate
  (:class:`comms.neighbours.BeaconValidator`), store
  (:class:`comms.neighbours.NeighbourTable`), notify :meth:`wait_for`.
- :meth:`BeaconLink.snapshot` copies the fresh neighbours, the reference and
  the missing ids under the lock.

Subscriptions follow the scenario graph exactly: one subscriber per heard
neighbour key (``dualbeacon/<fleet>/beacon/<id>``) rather than one wildcard
filtered in Python. Zenoh matches subscriptions at the publisher's side, so
beacons of cars this car does not hear are never sent to this process at
all: no decode cost for them (with a wildcard, every car of a 100-car fleet
would decode all 100 beacons) and no way for them to reach the consensus by
mistake. The reference is subscribed to only when the car is in
``reference_to``.
"""
from __future__ import annotations

import heapq
import threading
import time
from collections import deque
from collections.abc import Callable, Iterable
from typing import Any, NamedTuple, cast

import zenoh

from comms import messages as msg
from comms.auth import AUTH_REJECT_REASONS, Guard
from comms.messages import Beacon, Command, CommandAck, Reference, Telemetry
from comms.neighbours import BeaconValidator, NeighbourTable
from comms.pubthread import Doorbell
from comms.session import ZenohConfig, close_at_exit, open_session
from comms.threadstate import get_ident, keep_thread_state, kept
from base.errors import BeaconRejected, CommsError

#: Beacons kept per neighbour for :meth:`BeaconLink.beacons_at` (lockstep; a late link's newest usable
#: beacon trails the newest received by up to its delay, :data:`base.network.MAX_DELAY_S`).
HISTORY = 128
#: References kept for :meth:`BeaconLink.reference_at` (lockstep: scheduled updates).
REF_HISTORY = 64
#: Commands kept (lockstep: the remote's whole schedule, applied by their sender time).
COMMAND_HISTORY = 256
#: Minimum silence [s] after which a neighbour's lower sequence number is taken
#: as a restart rather than rejected (its liveliness DELETE also resets it).
RESTART_AFTER_S = 1.0


class Snapshot(NamedTuple):
    """What the control step reads: fresh neighbours, the reference, missing ids, and the
    fresh neighbours' beacon ages [s] (now minus receive time, same keys as ``neighbours``)."""

    neighbours: dict[str, Beacon]
    reference: Reference | None
    missing: list[str]
    ages_s: dict[str, float]


class BeaconLink:
    """A car's beacon exchange over Zenoh.

    Parameters
    ----------
    session_cfg : ZenohConfig
        How to open the session (the link owns it and closes it).
    fleet : str
        Fleet name (key prefix).
    robot_id : str
        This car.
    hears : iterable of str
        Neighbours this car hears (:func:`base.topology.hears`).
    hears_reference : bool
        Whether to subscribe to the remote-control reference.
    beacon_period_s : float, optional
        Nominal beacon period [s]; staleness is ``stale_periods`` of these.
    stale_periods : float, optional
        Default 3.
    reference_timeout_s : float, optional
        A reference older than this [s] (receive time) is dropped from the
        snapshot. Default 1.5 s (3x the remote's longest keep-alive).
    queue_len : int, optional
        Bound of each outgoing queue (drop-oldest beyond it).
    clock : callable, optional
        Receiver clock [s] for receive times; ``now_s`` given to
        :meth:`snapshot` must come from the same clock (:meth:`now`).
        Default ``time.monotonic``.
    on_beacon : callable or None, optional
        Called as ``on_beacon(beacon, rx_s)`` on Zenoh's callback thread after
        each accepted beacon (outside the link's lock; exceptions are
        counted as ``internal`` and swallowed). Keep it short.
    direct_callbacks : bool, optional
        True (default): the beacon, reference and presence handlers run directly on Zenoh's
        network thread (``zenoh.handlers.Callback(..., indirect=False)``), which saves the
        wake-up of zenoh-python's extra Python thread per subscriber on every beacon. The
        handlers are short and never block on I/O; Zenoh's thread waits for the GIL while
        another thread holds it (the control cycle, ~0.5 ms; Zenoh's leases are seconds).
        Each Zenoh thread that runs them keeps its Python thread state
        (:mod:`comms.threadstate`). False: zenoh-python's default, whose callback threads are
        not daemons: a process must then close the link before it can exit.
    publisher_thread : bool, optional
        True (default): beacons go through the bounded queue and this link's
        publisher thread, so the caller never enters Zenoh. False: the
        caller's thread ``put``s itself, saving the thread hand-off (see
        ``bench/bench_beacons.py``). That ``put`` only queues the message in
        Zenoh's own TX queue (congestion control DROP), but when that queue
        is full it waits up to Zenoh's ``wait_before_drop`` (1 ms) before
        dropping. Telemetry always goes through the thread.
    """

    def __init__(self, session_cfg: ZenohConfig, fleet: str, robot_id: str, hears: Iterable[str],
                 hears_reference: bool, *, beacon_period_s: float = 0.02, stale_periods: float = 3,
                 reference_timeout_s: float = 1.5, queue_len: int = 64,
                 clock: Callable[[], float] = time.monotonic,
                 on_beacon: Callable[[Beacon, float], None] | None = None,
                 direct_callbacks: bool = True, publisher_thread: bool = True, guard: Guard | None = None,
                 impair: Callable[[Beacon], float | None] | None = None) -> None:
        self.config = session_cfg
        self.fleet, self.robot_id = fleet, robot_id
        self.hears = tuple(hears)
        if robot_id in self.hears:
            raise ValueError(f"{robot_id} cannot hear itself")
        self.hears_reference = bool(hears_reference)
        self._clock = clock
        self._on_beacon_cb = on_beacon
        self.direct_callbacks = bool(direct_callbacks)
        self.publisher_thread = bool(publisher_thread)
        self._lock = threading.Lock()
        self._arrived = threading.Condition(self._lock)
        self.table = NeighbourTable(self.hears, beacon_period_s, stale_periods)
        # A lower seq after >= RESTART_AFTER_S of silence is a restarted firmware
        # (a process restart takes longer than that; TCP never reorders one sender).
        self.validator = BeaconValidator(self.hears, restart_after_s=max(RESTART_AFTER_S, self.table.timeout_s))
        self.reference_timeout_s = float(reference_timeout_s)
        self._history: dict[str, deque[Beacon]] = {r: deque(maxlen=HISTORY) for r in self.hears}
        self._ref: tuple[Reference, float] | None = None
        self._ref_history: deque[Reference] = deque(maxlen=REF_HISTORY)
        self.reference_rejected: dict[str, int] = {r: 0 for r in msg.REJECT_REASONS}
        # with a guard, a beacon's tag is verified before the validator sees it; its rejections count beside the others
        self.guard = guard
        if guard is not None:
            self.validator = guard.wrap(self.validator)  # type: ignore[assignment]
            self.reference_rejected.update(dict.fromkeys(AUTH_REJECT_REASONS, 0))
        # network conditions (comms/impair.py): ``impair(beacon)`` is None (lost) or its delay [s]; a
        # late beacon waits in ``_late`` (a heap by due time) until a snapshot at or after its due time
        self.impair = impair
        self._late: list[tuple[float, int, Beacon]] = []
        self.impaired_lost = 0
        self.impaired_late = 0
        self.impaired_by: dict[str, list[int]] = {r: [0, 0] for r in self.hears}   # sender: [seen, lost]
        # fleet commands (to this car or to all), always heard: any car can be armed, stopped, killed
        self.command_rejected: dict[str, int] = {r: 0 for r in msg.REJECT_REASONS}
        if guard is not None:
            self.command_rejected.update(dict.fromkeys(AUTH_REJECT_REASONS, 0))
        self.commands_accepted = 0
        self._cmd_pending: deque[Command] = deque(maxlen=COMMAND_HISTORY)
        self._cmd_history: deque[Command] = deque(maxlen=COMMAND_HISTORY)
        self._remote_rx: float | None = None   # receive time of the remote's last verified message [s]
        self._out_acks: deque[bytes] = deque(maxlen=queue_len)
        self._alive: set[str] = set()
        self.received = 0
        self.published = 0
        self.telemetry_published = 0
        self.queue_drops = 0
        self.publish_errors = 0
        # Outgoing: bounded deques (drop-oldest): beacons already encoded, telemetry
        # as objects (its JSON is encoded on the publisher thread). The publisher
        # thread sleeps on a comms.pubthread.Doorbell (an eventfd: the waker's write
        # releases the GIL, so the woken thread gets it at once); a burst costs one wake-up.
        self._out_beacons: deque[bytes] = deque(maxlen=queue_len)
        self._out_telemetry: deque[Telemetry] = deque(maxlen=queue_len)
        self._bell = Doorbell()
        self._sending = False
        self._closed = False
        self._waiting = 0  # threads in wait_for / wait_reference (notify only when someone waits)

        # Keys are checked (ProtocolError) before anything is opened.
        self._beacon_key = msg.beacon_key(fleet, robot_id)
        self._telemetry_key = msg.telemetry_key(fleet, robot_id)
        keys = {msg.beacon_key(fleet, r): r for r in self.hears}

        self.session = open_session(session_cfg)
        self._subs: list[Any] = []
        try:
            self._pub = self.session.declare_publisher(
                self._beacon_key, congestion_control=zenoh.CongestionControl.DROP, express=True,
                priority=zenoh.Priority.REAL_TIME)
            self._tpub = self.session.declare_publisher(
                self._telemetry_key, congestion_control=zenoh.CongestionControl.DROP)
            for key in keys:
                self._subs.append(self.session.declare_subscriber(key, self._handler(self._beacon_handler(key))))
            if self.hears_reference:
                self._subs.append(self.session.declare_subscriber(msg.reference_key(fleet),
                                                                  self._handler(self._on_reference)))
            for target in (robot_id, msg.ALL):
                self._subs.append(self.session.declare_subscriber(msg.command_key(fleet, target),
                                                                  self._handler(self._on_command)))
            self._ack_key = msg.ack_key(fleet, robot_id)
            self._apub = self.session.declare_publisher(self._ack_key, congestion_control=zenoh.CongestionControl.DROP)
            # Presence too: zenoh-python's indirect callback thread is no daemon and lives until its
            # subscriber is undeclared, so a process that never closed its link could not exit (zenoh-python#434).
            self._alive_sub = self.session.liveliness().declare_subscriber(
                msg.alive_wildcard(fleet), self._handler(self._on_alive), history=True)
            self._token = self.session.liveliness().declare_token(msg.alive_key(fleet, robot_id))
        except Exception as exc:
            self.session.close()
            raise CommsError(f"cannot declare zenoh entities for {robot_id}: {exc}") from exc
        self._thread = threading.Thread(target=self._publisher, name=f"zenoh-pub-{robot_id}", daemon=True)
        self._thread.start()
        close_at_exit(self)

    def _handler(self, fn: Callable[[zenoh.Sample], None]) -> Any:
        if self.direct_callbacks:
            return zenoh.handlers.Callback(fn, indirect=False)
        return fn

    # ----------------------------------------------------------------- clock

    def now(self) -> float:
        """The link's receive clock [s]."""
        return self._clock()

    # ----------------------------------------------------------------- outgoing

    def publish_beacon(self, beacon: Beacon) -> None:
        """Encode a beacon and queue it for sending (non-blocking; drops the oldest when full).

        Never raises: a beacon that cannot be encoded is counted in ``publish_errors``.
        """
        try:
            payload = msg.encode_beacon(beacon)
            if self.guard is not None:  # signed with this car's HMAC key
                payload = self.guard.sign(self._beacon_key, payload)
        except Exception:  # noqa: BLE001 - a bad beacon must not reach the control loop
            self.publish_errors += 1
            return
        if not self.publisher_thread:
            try:
                self._pub.put(payload)
                self.published += 1
            except Exception:  # noqa: BLE001 - a closed session must not reach the control loop
                self.publish_errors += 1
            return
        bell = self._bell
        with bell.lock:
            out = self._out_beacons
            if len(out) == out.maxlen:
                self.queue_drops += 1
            out.append(payload)
            wake, bell.armed = bell.armed, False
        if wake:
            bell.ring()

    def publish_telemetry(self, telemetry: Telemetry) -> None:
        """Queue telemetry for sending (non-blocking; drops the oldest when full)."""
        bell = self._bell
        with bell.lock:
            if len(self._out_telemetry) == self._out_telemetry.maxlen:
                self.queue_drops += 1
            self._out_telemetry.append(telemetry)
            wake, bell.armed = bell.armed, False
        if wake:
            bell.ring()

    def _publisher(self) -> None:
        # One item per turn, beacons first (a beacon queued while telemetry is being sent
        # goes next), and as little Python as possible between the wake-up and the put:
        # on the beacon path every step runs cold, at ~1-10 us each.
        beacons, tele, acks, bell = self._out_beacons, self._out_telemetry, self._out_acks, self._bell
        lock = bell.lock
        while True:
            bell.wait()
            while True:  # until the queues are empty, then sleep again
                with lock:
                    if beacons:
                        payload, t = beacons.popleft(), None
                    elif acks:
                        self._put_ack(acks.popleft())
                        continue
                    elif tele:
                        payload, t = None, tele.popleft()
                    else:
                        self._sending = False
                        if bell.stopping:
                            return
                        bell.armed = True
                        break
                    self._sending = True
                if payload is not None:
                    try:
                        self._pub.put(payload)
                        self.published += 1
                    except Exception:  # noqa: BLE001 - a closing session must not kill the thread
                        self.publish_errors += 1
                else:
                    try:
                        self._tpub.put(msg.encode_telemetry(t))
                        self.telemetry_published += 1
                    except Exception:  # noqa: BLE001
                        self.publish_errors += 1

    def _put_ack(self, payload: bytes) -> None:
        try:
            self._apub.put(payload)
        except Exception:  # noqa: BLE001 - a closing session must not kill the thread
            self.publish_errors += 1

    def publish_ack(self, ack: CommandAck) -> None:
        """Encode, sign and queue a command's answer (non-blocking; never raises: counted on failure)."""
        try:
            payload = msg.encode_command_ack(ack)
            if self.guard is not None:
                payload = self.guard.sign(self._ack_key, payload)
        except Exception:  # noqa: BLE001 - a bad ack must not reach the control loop
            self.publish_errors += 1
            return
        bell = self._bell
        with bell.lock:
            self._out_acks.append(payload)
            wake, bell.armed = bell.armed, False
        if wake:
            bell.ring()

    def flush(self, timeout_s: float = 1.0) -> bool:
        """Wait until the outgoing queues are empty (tests, shutdown). Returns False on timeout."""
        end = time.monotonic() + timeout_s
        while time.monotonic() < end:
            with self._bell.lock:
                if not (self._out_beacons or self._out_telemetry or self._out_acks or self._sending):
                    return True
            time.sleep(0.001)
        return False

    # ----------------------------------------------------------------- incoming

    def _beacon_handler(self, key: str) -> Callable[[zenoh.Sample], None]:
        on_beacon = self._on_beacon
        return lambda sample: on_beacon(key, sample)

    def _on_beacon(self, key: str, sample: zenoh.Sample) -> None:
        # ``key`` is the subscription's (exact) key, not the sample's: reading the sample's costs ~7 us cold
        # a beacon. A put on a wildcard (``beacon/*``) reaches every subscription; the beacon must name
        # this one's car either way (sender_mismatch otherwise).
        try:
            payload = sample.payload.to_bytes()
        except Exception:  # noqa: BLE001
            with self._lock:
                self.validator.counts["internal"] += 1
            return
        with self._lock:  # the Condition's own lock: a C-level enter/exit, not Condition's Python methods
            now = self._clock()
            self.received += 1
            b = self.validator.accept(key, payload, now)
            if b is None:
                return
            if self.impair is not None and not self._impaired(b, now):
                return
            self.table.update(b, now)
            self._history[b.robot_id].append(b)
            if self._waiting:
                self._arrived.notify_all()
        if self._on_beacon_cb is not None:
            try:
                self._on_beacon_cb(b, now)
            except Exception:  # noqa: BLE001 - the user's callback must not kill Zenoh's thread
                with self._lock:
                    self.validator.counts["internal"] += 1
        if get_ident() not in kept and self.direct_callbacks:
            keep_thread_state()  # this Zenoh thread's next calls reuse its Python thread state

    def _impaired(self, b: Beacon, now: float) -> bool:
        """Apply the network conditions to an accepted beacon (the lock held): True to take it now."""
        try:
            delay = cast(Callable[[Beacon], float | None], self.impair)(b)
        except Exception:  # noqa: BLE001 - the model must not kill Zenoh's thread
            self.validator.counts["internal"] += 1
            return False
        by = self.impaired_by.setdefault(b.robot_id, [0, 0])
        by[0] += 1
        if delay is None:
            self.impaired_lost += 1
            by[1] += 1
            return False
        if delay <= 0.0:
            return True
        self.impaired_late += 1
        heapq.heappush(self._late, (now + delay, b.seq, b))
        return False

    def _release_late(self, now_s: float) -> None:
        """Hand the late beacons due by ``now_s`` to the table, received at their due time (the lock held);
        one overtaken by a newer beacon of its sender is dropped, as the sequence check would."""
        while self._late and self._late[0][0] <= now_s:
            due, _, b = heapq.heappop(self._late)
            last = self.table.last_seq(b.robot_id)
            if last is not None and b.seq <= last:
                self.validator.counts["sequence"] += 1
                continue
            self.table.update(b, due)
            self._history[b.robot_id].append(b)

    def _on_reference(self, sample: zenoh.Sample) -> None:
        if get_ident() not in kept and self.direct_callbacks:
            keep_thread_state()
        try:
            key = str(sample.key_expr)
            payload = sample.payload.to_bytes()
            if self.guard is not None:  # the remote's Ed25519 tag, checked before decoding
                payload = self.guard.open(key, payload)
            ref = msg.decode_reference(payload, key)
        except BeaconRejected as exc:
            with self._lock:
                self.reference_rejected[exc.reason] = self.reference_rejected.get(exc.reason, 0) + 1
            return
        except Exception:  # noqa: BLE001
            with self._lock:
                self.reference_rejected["internal"] = self.reference_rejected.get("internal", 0) + 1
            return
        with self._lock:
            now = self._clock()
            if self._ref is not None and ref.seq <= self._ref[0].seq and now - self._ref[1] <= self.reference_timeout_s:
                self.reference_rejected["sequence"] += 1
                return
            self._ref = (ref, now)
            # keep one entry per sender timestamp (a lockstep remote re-sends its schedule)
            if not self._ref_history or self._ref_history[-1].timestamp_s != ref.timestamp_s:
                if any(r.timestamp_s == ref.timestamp_s for r in self._ref_history):
                    self._ref_history = deque((r for r in self._ref_history if r.timestamp_s != ref.timestamp_s),
                                              maxlen=REF_HISTORY)
                self._ref_history.append(ref)
            if self._waiting:
                self._arrived.notify_all()

    def _on_command(self, sample: zenoh.Sample) -> None:
        # verified (the remote's Ed25519 key) and checked, then queued for the control loop; a lockstep
        # remote re-sends its schedule (same sender time and seq): kept once
        if get_ident() not in kept and self.direct_callbacks:
            keep_thread_state()
        try:
            key = str(sample.key_expr)
            payload = sample.payload.to_bytes()
            if self.guard is not None:
                payload = self.guard.open(key, payload)
            cmd = msg.decode_command(payload, key)
        except BeaconRejected as exc:
            with self._lock:
                self.command_rejected[exc.reason] = self.command_rejected.get(exc.reason, 0) + 1
            return
        except Exception:  # noqa: BLE001
            with self._lock:
                self.command_rejected["internal"] = self.command_rejected.get("internal", 0) + 1
            return
        with self._lock:
            self._remote_rx = self._clock()
            if cmd.command == msg.CommandKind.HEARTBEAT:
                return
            # no order check: commands to the car and to all come by two publishers, which Zenoh may
            # reorder; a replay is the signature's to refuse (its timestamp), a repeat is dropped here
            if any(c.seq == cmd.seq and c.timestamp_s == cmd.timestamp_s for c in self._cmd_history):
                return
            self.commands_accepted += 1
            self._cmd_pending.append(cmd)
            self._cmd_history.append(cmd)

    def take_commands(self) -> list[Command]:
        """The commands accepted since the last call, oldest first (real time: they apply on receipt)."""
        with self._lock:
            out = list(self._cmd_pending)
            self._cmd_pending.clear()
            return out

    def commands_stamped(self, t_from_s: float, t_to_s: float) -> list[Command]:
        """The accepted commands stamped in ``(t_from_s, t_to_s]`` of sender time (lockstep), oldest first."""
        with self._lock:
            return sorted((c for c in self._cmd_history if t_from_s < c.timestamp_s <= t_to_s),
                          key=lambda c: (c.timestamp_s, c.seq))

    def remote_heard_s(self) -> float | None:
        """Receive time [s] (the link's clock) of the remote's last verified command or reference."""
        with self._lock:
            ref = self._ref[1] if self._ref is not None else None
            return max((t for t in (self._remote_rx, ref) if t is not None), default=None)

    def _on_alive(self, sample: zenoh.Sample) -> None:
        try:
            _, kind, robot = msg.parse_key(str(sample.key_expr))
        except Exception:  # noqa: BLE001 - not one of ours
            return
        if kind != "alive" or robot is None:
            return
        with self._lock:
            if sample.kind == zenoh.SampleKind.DELETE:
                self._alive.discard(robot)
                # Its session is gone: a restart may begin again at seq 0, and
                # its last beacon no longer counts.
                self.validator.forget(robot)
                self.table.forget(robot)
            else:
                self._alive.add(robot)

    # ----------------------------------------------------------------- reads

    def snapshot(self, now_s: float) -> Snapshot:
        """Fresh neighbours, the reference (None when absent or older than the timeout), missing ids.

        Parameters
        ----------
        now_s : float
            Current time on the link's clock [s] (:meth:`now`).
        """
        with self._lock:
            if self._late:
                self._release_late(now_s)
            ref = None
            if self._ref is not None and now_s - self._ref[1] <= self.reference_timeout_s:
                ref = self._ref[0]
            fresh = self.table.fresh(now_s)
            ages = {r: self.table.age_s(r, now_s) or 0.0 for r in fresh}
            return Snapshot(fresh, ref, self.table.missing(now_s), ages)

    def reference_received(self) -> tuple[Reference, float] | None:
        """The last accepted reference and its receive time [s], whatever its age."""
        with self._lock:
            return self._ref

    def reference_at(self, t_s: float) -> Reference | None:
        """The latest received update whose sender timestamp is at or before ``t_s`` (lockstep).

        A lockstep remote sends its schedule ahead (timestamps in simulated time), so this is
        deterministic: the answer does not depend on when the updates arrived.
        """
        with self._lock:
            best = None
            for r in self._ref_history:
                if r.timestamp_s <= t_s and (best is None or r.timestamp_s >= best.timestamp_s):
                    best = r
            return best

    def wait_reference(self, timeout_s: float) -> bool:
        """Block until some reference has arrived (bounded, wall clock). Returns False on timeout."""
        return self._wait_until(lambda: self._ref is not None, timeout_s)

    def _wait_until(self, done: Callable[[], bool], timeout_s: float) -> bool:
        """Block until ``done()`` (checked under the arrival lock, on every arrival); False on timeout [s]."""
        end = time.monotonic() + max(0.0, timeout_s)
        with self._arrived:
            self._waiting += 1
            try:
                while not done():
                    left = end - time.monotonic()
                    if left <= 0:
                        return False
                    self._arrived.wait(left)
                return True
            finally:
                self._waiting -= 1

    def wait_for(self, seq_by_robot: dict[str, int], timeout_s: float) -> bool:
        """Block until each listed neighbour's beacon with ``seq >= `` the given one has arrived.

        Parameters
        ----------
        seq_by_robot : dict of str to int
            Neighbour id -> minimum sequence number.
        timeout_s : float
            Bound on the wait [s] (wall clock).

        Returns
        -------
        bool
            True when all arrived, False on timeout.
        """
        unknown = set(seq_by_robot) - set(self.hears)
        if unknown:
            raise ValueError(f"{self.robot_id} does not hear {sorted(unknown)}")

        def done() -> bool:
            for r, s in seq_by_robot.items():
                h = self._history[r]
                if not h or h[-1].seq < s:
                    return False
            return True

        return self._wait_until(done, timeout_s)

    def beacons_at(self, seq_by_robot: dict[str, int]) -> dict[str, Beacon]:
        """The exact beacons with the given sequence numbers, where still held (lockstep).

        A neighbour may already be one step ahead; this returns its step k-1
        beacon, not its newest, so lockstep stays deterministic.
        """
        out: dict[str, Beacon] = {}
        with self._lock:
            for r, s in seq_by_robot.items():
                for b in self._history.get(r, ()):
                    if b.seq == s:
                        out[r] = b
                        break
        return out

    def alive_peers(self) -> set[str]:
        """Cars whose liveliness token is visible (this car excluded)."""
        with self._lock:
            return set(self._alive) - {self.robot_id}

    def counters(self) -> dict[str, Any]:
        """Received / published / dropped counts and rejections by reason."""
        with self._lock:
            return {"received": self.received, "accepted": self.validator.accepted,
                    "rejected": dict(self.validator.counts), "reference_rejected": dict(self.reference_rejected),
                    "command_rejected": dict(self.command_rejected), "commands_accepted": self.commands_accepted,
                    "published": self.published, "telemetry_published": self.telemetry_published,
                    "queue_drops": self.queue_drops, "publish_errors": self.publish_errors,
                    "impaired_lost": self.impaired_lost, "impaired_late": self.impaired_late,
                    "impaired_by": {r: tuple(v) for r, v in self.impaired_by.items()}}

    # ----------------------------------------------------------------- close

    def close(self) -> None:
        """Send what is queued, stop the publisher thread, undeclare everything, close the session."""
        if self._closed:
            return
        self._closed = True
        self._bell.stop()  # publishes after this never ring (the thread is ending)
        self._thread.join(timeout=2.0)
        for ent in [self._token, self._alive_sub, *self._subs, self._pub, self._tpub, self._apub]:
            try:
                ent.undeclare()
            except Exception:  # noqa: BLE001 - already gone with the session
                pass
        try:
            self.session.close()
        except Exception:  # noqa: BLE001
            pass

    def __enter__(self) -> "BeaconLink":
        return self

    def __exit__(self, *exc: object) -> None:
        self.close()
