"""The small interfaces the firmware (and the emulated plant nodes) see.

In the spirit of ArduPilot's AP_HAL, each device has one small interface
with a stated timing contract (:class:`SensorSource`, :class:`MotorSink`,
:class:`HeartbeatSink`, :class:`BusMonitor`, :class:`DriverMonitor`);
:class:`FirmwareIO` is all of them, the firmware shell's parameter type.
:class:`CarIO` implements it over any :class:`FrameBus` (a
:class:`hal.bus.CanBus`, or the re-simulation's log) for one car;
:class:`PlantBusIO` is the other end: it emulates the IMU, encoder and
motor-driver nodes of many cars on one bus. The interfaces are
``runtime_checkable``, so a stand-in is checked against them.

Every received frame goes through a :class:`hal.codec.E2EReceiver`, so bad
CRCs, repeated/skipped counters, wrong lengths and unknown ids of *this*
car's node are dropped and counted (``rejected``). Frames of other nodes are
ignored before decoding (cheap: one shift) and counted in ``foreign_frames``.
Error frames are counted by the bus (:meth:`CarIO.health`); a bus-off raises
:class:`base.errors.BusOffError` out of the read call.
"""
from __future__ import annotations

import time
from collections import deque
from dataclasses import dataclass
from typing import Callable, Iterable, Protocol, Sequence, runtime_checkable

from hal import codec
from hal.bus import BusHealth, PreparedFrame
from hal.frames import (
    EncoderSample,
    Frame,
    FirmwareState,
    Heartbeat,
    ImuSample,
    MotorCommand,
    MotorStatus,
    NodeRole,
)
from base.errors import ProtocolError

_SHIFT = codec.NODE_SHIFT


def _remaining(deadline: float | None, clock: Callable[[], float]) -> float | None:
    """Seconds left until ``deadline`` (never negative), or None for no deadline."""
    return None if deadline is None else max(0.0, deadline - clock())


@dataclass(slots=True)
class SensorSet:
    """One fresh IMU and encoder sample of a car.

    Attributes
    ----------
    imu : ImuSample
        The newest IMU sample.
    encoders : EncoderSample
        The newest encoder sample; counts **unwrapped** (continuous since the
        first frame) by :class:`CarIO`.
    timestamp_s : float
        Receive timestamp of the later of the two frames, s (interface clock, epoch based).
    periods : int
        Sample periods since the previous set this reader returned, from the IMU frames' rolling
        counters (1..16; 1 for the first set): 2 when a frame was lost on the bus in between.
        ``firmware_py.sensor_stream.latest_sensors`` adds those of the sets it drops.
    """

    imu: ImuSample
    encoders: EncoderSample
    timestamp_s: float
    periods: int = 1


# ------------------------------------------------------------------ interfaces
@runtime_checkable
class SensorSource(Protocol):
    """Sensors of one car.

    Timing contract: :meth:`read_sensors` returns as soon as both an IMU and
    an encoder frame newer than the previous set have arrived, or returns
    None once ``timeout_s`` has passed (it never waits longer than
    ``timeout_s`` plus the time to drain frames already queued).
    """

    def read_sensors(self, timeout_s: float | None) -> SensorSet | None: ...


@runtime_checkable
class MotorSink(Protocol):
    """The motor driver of one car.

    Timing contract: :meth:`write_motor` does not block (it queues one frame);
    the driver's watchdog zeroes torque when no valid command came for 50 ms,
    so the caller must write at least every 50 ms. :meth:`prepare_motor` encodes
    a command ahead, so that :meth:`send_motor` at a deadline is the send alone.
    """

    def write_motor(self, cmd: MotorCommand) -> None: ...

    def prepare_motor(self, cmd: MotorCommand) -> PreparedFrame: ...

    def send_motor(self, prepared: PreparedFrame) -> None: ...


@runtime_checkable
class HeartbeatSink(Protocol):
    """Heartbeat of one node. Timing contract: call at 10 Hz (the DBC cycle time); never blocks."""

    def send_heartbeat(self, state: FirmwareState) -> None: ...


@runtime_checkable
class BusMonitor(Protocol):
    """Bus health. Timing contract: a cheap snapshot, callable every cycle."""

    def health(self) -> BusHealth: ...


@runtime_checkable
class DriverMonitor(Protocol):
    """The motor driver's newest status (None before the first). Timing contract: an attribute read."""

    last_status: MotorStatus | None


@runtime_checkable
class FirmwareIO(SensorSource, MotorSink, HeartbeatSink, BusMonitor, DriverMonitor, Protocol):
    """Everything the firmware shell does with its car: each interface's timing contract holds."""


@runtime_checkable
class FrameBus(Protocol):
    """What :class:`CarIO` and :class:`PlantBusIO` need of a CAN bus (:class:`hal.bus.CanBus` is one).

    Timing contract: :meth:`recv` returns a queued frame at once, else waits up to ``timeout_s``
    (None: forever); the sends queue one frame and never block; :meth:`health` is a cheap snapshot.
    """

    def recv(self, timeout_s: float | None = 0.0) -> Frame | None: ...

    def send(self, frame: Frame) -> None: ...

    def prepare(self, frame: Frame) -> PreparedFrame: ...

    def send_prepared(self, prepared: PreparedFrame) -> None: ...

    def set_filters(self, filters: Sequence[tuple[int, int]] | None) -> None: ...

    def health(self) -> BusHealth: ...


# ------------------------------------------------------------------ firmware side
def node_filters(node_ids: Iterable[int], except_commands: Iterable[int] = ()) -> list[tuple[int, int]]:
    """CAN acceptance filters ``(can_id, can_mask)`` passing every frame of these nodes.

    Parameters
    ----------
    node_ids : iterable of int
        Car node ids, 1..63.
    except_commands : iterable of int
        Command numbers (the low 5 bits) left out: the frames this process sends itself, which a
        CAN controller never receives back but a ``udp_multicast`` socket would. With any, the
        filters are exact ids (up to 32 per node); without, one mask per node.
    """
    skip = frozenset(except_commands)
    if not skip:
        return [(n << _SHIFT, codec.MAX_STANDARD_ID & ~codec.COMMAND_MASK) for n in node_ids]
    return [(n << _SHIFT | c, codec.MAX_STANDARD_ID) for n in node_ids for c in range(codec.COMMAND_MASK + 1)
            if c not in skip]


#: :class:`CarIO` pairs an IMU and an encoder sample received less than this many sample periods
#: apart (more than 1/2, so nodes at any phase pair; less than 1, so a lost frame is seen).
PAIR_WINDOW = 0.75


class CarIO:
    """The firmware's view of its car on a CAN bus.

    Parameters
    ----------
    bus : FrameBus
        An open bus (shared with nothing else in this process that reads it).
    node_id : int
        This car's node id, 1..63.
    clock : callable, optional
        Monotonic clock, s (for deadlines and heartbeat uptime).
    sample_period_s : float, optional
        The IMU's and encoders' sample period, s. When given, a set pairs only samples received
        less than :data:`PAIR_WINDOW` periods apart (see :meth:`read_sensors`); None pairs the
        newest of each, however far apart.

    Attributes
    ----------
    unpaired_samples : int
        Samples :meth:`read_sensors` set aside because their partner was a period older.
    last_status : MotorStatus or None
        The newest motor-driver status.
    last_status_rx_s : float or None
        ``clock()`` when it arrived, s.
    heartbeats : dict[NodeRole, Heartbeat]
        The newest heartbeat of each of this car's nodes.
    foreign_frames : int
        Frames of other nodes, ignored.
    """

    def __init__(self, bus: FrameBus, node_id: int, clock: Callable[[], float] = time.monotonic,
                 sample_period_s: float | None = None) -> None:
        if not (isinstance(node_id, int) and codec.MIN_NODE_ID <= node_id <= codec.MAX_NODE_ID):
            raise ProtocolError(f"node_id must be an int in 1..63, got {node_id!r}")
        if sample_period_s is not None and not sample_period_s > 0.0:
            raise ProtocolError(f"sample_period_s must be > 0 s, got {sample_period_s!r}")
        self.bus = bus
        self.node_id = node_id
        self._pair_window_s = None if sample_period_s is None else PAIR_WINDOW * sample_period_s
        self.unpaired_samples = 0
        self._clock = clock
        self._t0 = clock()
        self.receiver = codec.E2EReceiver()
        self._unwrap = codec.EncoderUnwrapper()
        self._imu: ImuSample | None = None
        self._enc: EncoderSample | None = None
        self._imu_ts = 0.0
        self._enc_ts = 0.0
        self._imu_ctr = 0                  # rolling counter of the newest IMU frame
        self._set_ctr: int | None = None   # ... of the IMU frame in the last set returned
        self._cmd_counter = 0
        self.last_status: MotorStatus | None = None
        self.last_status_rx_s: float | None = None
        self.heartbeats: dict[NodeRole, Heartbeat] = {}
        self.foreign_frames = 0

    def filter_own_node(self) -> None:
        """Receive only this car's frames, less the firmware's own (in the kernel on socketcan and
        udp_multicast); :attr:`foreign_frames` stays 0."""
        self.bus.set_filters(node_filters([self.node_id], codec.commands_sent_by("Firmware")))

    @property
    def rejected(self) -> dict[str, int]:
        """Rejected frames of this car's node by reason (see :data:`hal.codec.REJECT_REASONS`)."""
        return self.receiver.counts

    def _handle(self, frame) -> None:
        if frame.is_error_frame:
            return  # counted by the bus (health)
        if frame.arbitration_id >> _SHIFT != self.node_id or frame.is_extended_id:
            self.foreign_frames += 1
            return
        msg = self.receiver.accept(frame)
        if msg is None:
            return
        if isinstance(msg, ImuSample):
            self._imu, self._imu_ts = msg, frame.timestamp_s
            self._imu_ctr = codec.frame_counter(frame)
        elif isinstance(msg, EncoderSample):
            self._enc, self._enc_ts = self._unwrap(msg), frame.timestamp_s
        elif isinstance(msg, MotorStatus):
            self.last_status, self.last_status_rx_s = msg, self._clock()
        elif isinstance(msg, Heartbeat):
            self.heartbeats[msg.role] = msg

    def read_sensors(self, timeout_s: float | None) -> SensorSet | None:
        """Wait for a fresh IMU and encoder sample of this car.

        Parameters
        ----------
        timeout_s : float or None
            Longest wait, s (0: only what is queued; None: forever).

        Returns
        -------
        SensorSet or None
            None when the deadline passed first (a partial set is kept for the next call).

        Raises
        ------
        BusOffError, BusError
            From the bus.

        Notes
        -----
        With ``sample_period_s``, two samples received a period or more apart are from different
        sample instants: the frame of the other stream in between was lost (or rejected). Paired
        anyway, every later set would pair the IMU of one instant with the encoders of the one
        before (the set completes at the first frame of each instant). The older sample is set
        aside instead and the set waits for the newer one's partner. Independent nodes at any
        phase to each other still pair: the newest samples of the two are at most half a period
        apart one way round, and the window is :data:`PAIR_WINDOW` periods.
        """
        bus_recv = self.bus.recv
        clock = self._clock
        deadline = None if timeout_s is None else clock() + timeout_s
        window = self._pair_window_s
        while True:
            while self._imu is None or self._enc is None:
                frame = bus_recv(_remaining(deadline, clock))
                if frame is None:
                    return None
                self._handle(frame)
            if window is None or abs(self._imu_ts - self._enc_ts) < window:
                break
            if self._imu_ts < self._enc_ts:
                self._imu = None
            else:
                self._enc = None
            self.unpaired_samples += 1
        ctr, last = self._imu_ctr, self._set_ctr
        self._set_ctr = ctr
        out = SensorSet(self._imu, self._enc, max(self._imu_ts, self._enc_ts),
                        1 if last is None else ((ctr - last) & 15) or 16)
        self._imu = self._enc = None
        return out

    def write_motor(self, cmd: MotorCommand) -> None:
        """Send a motor command for this car (rolling counter kept here).

        Raises
        ------
        ProtocolError
            ``cmd.node_id`` is another car's, or a value is NaN.
        BusError
            From the bus.
        """
        self.send_motor(self.prepare_motor(cmd))

    def prepare_motor(self, cmd: MotorCommand) -> PreparedFrame:
        """Encode a motor command for this car now, to send with :meth:`send_motor`.

        It carries the next rolling counter, which advances only when a frame is sent: a prepared
        command never sent (the loop stopped) leaves no gap the driver would drop the next one for.
        Prepare and send one command at a time.

        Raises
        ------
        ProtocolError
            ``cmd.node_id`` is another car's, or a value is NaN.
        """
        if cmd.node_id != self.node_id:
            raise ProtocolError(f"CarIO {self.node_id} cannot command node {cmd.node_id}")
        return self.bus.prepare(codec.encode_motor_command(cmd, self._cmd_counter))

    def send_motor(self, prepared: PreparedFrame) -> None:
        """Send a command from :meth:`prepare_motor`. Raises BusError from the bus."""
        self.bus.send_prepared(prepared)
        self._cmd_counter = (self._cmd_counter + 1) & 0xF

    def send_heartbeat(self, state: FirmwareState) -> None:
        """Send this firmware's heartbeat (uptime from this object's creation)."""
        uptime_ms = int((self._clock() - self._t0) * 1000.0)
        self.bus.send(codec.encode_heartbeat(Heartbeat(self.node_id, NodeRole.FIRMWARE, int(state), uptime_ms)))

    def poll(self) -> None:
        """Handle every frame already queued without waiting (status and heartbeats too)."""
        while True:
            frame = self.bus.recv(0.0)
            if frame is None:
                return
            self._handle(frame)

    def health(self) -> BusHealth:
        """The bus's health snapshot."""
        return self.bus.health()


# ------------------------------------------------------------------ plant side
class PlantBusIO:
    """The emulated IMU, encoder and motor-driver nodes of many cars on one bus.

    Parameters
    ----------
    bus : FrameBus
        An open bus.
    node_ids : iterable of int
        The cars' node ids, 1..63.
    clock : callable, optional
        Monotonic clock, s.

    Attributes
    ----------
    receivers : dict[int, E2EReceiver]
        One E2E receiver per node (``receivers[n].counts`` are node n's rejections).
    last_command : dict[int, MotorCommand]
        The newest valid command of each node.
    last_command_rx_s : dict[int, float]
        ``clock()`` when it arrived, s (for the driver watchdog).
    firmware_heartbeats : dict[int, Heartbeat]
        The newest firmware heartbeat of each node.
    foreign_frames : int
        Frames of nodes not in ``node_ids`` (ignored).
    """

    def __init__(self, bus: FrameBus, node_ids: Iterable[int], clock: Callable[[], float] = time.monotonic) -> None:
        self.bus = bus
        self.node_ids = tuple(node_ids)
        for n in self.node_ids:
            if not (isinstance(n, int) and codec.MIN_NODE_ID <= n <= codec.MAX_NODE_ID):
                raise ProtocolError(f"node ids must be ints in 1..63, got {n!r}")
        if len(set(self.node_ids)) != len(self.node_ids):
            raise ProtocolError(f"duplicate node ids: {self.node_ids}")
        self._clock = clock
        self.receivers = {n: codec.E2EReceiver() for n in self.node_ids}
        self._imu_counter = dict.fromkeys(self.node_ids, 0)
        self._enc_counter = dict.fromkeys(self.node_ids, 0)
        self.last_command: dict[int, MotorCommand] = {}
        self.last_command_rx_s: dict[int, float] = {}
        self.firmware_heartbeats: dict[int, Heartbeat] = {}
        self.foreign_frames = 0
        self._queued: dict[int, deque[MotorCommand]] = {n: deque() for n in self.node_ids}

    def filter_own_nodes(self) -> None:
        """Receive only the frames of these cars' nodes, less the emulated nodes' own (so: the firmware's
        and any unknown command); see :meth:`CanBus.set_filters`."""
        self.bus.set_filters(node_filters(self.node_ids, codec.commands_sent_by("MotorDriver", "ImuNode",
                                                                                 "EncoderNode")))

    @property
    def rejected(self) -> dict[str, int]:
        """Rejections summed over all nodes, by reason."""
        out = dict.fromkeys(codec.REJECT_REASONS, 0)
        for r in self.receivers.values():
            for k, v in r.counts.items():
                out[k] = out.get(k, 0) + v
        return out

    def send_sensors(self, node_id: int, imu: ImuSample, enc: EncoderSample) -> None:
        """Send one IMU and one encoder frame of a car (rolling counters kept per node).

        Raises
        ------
        ProtocolError
            Unknown node, or sample of another node, or NaN.
        """
        if node_id not in self._imu_counter or imu.node_id != node_id or enc.node_id != node_id:
            raise ProtocolError(f"send_sensors: node {node_id} (samples of {imu.node_id}, {enc.node_id})")
        send = self.bus.send
        c = self._imu_counter[node_id]
        send(codec.encode_imu(imu, c))
        self._imu_counter[node_id] = (c + 1) & 0xF
        c = self._enc_counter[node_id]
        send(codec.encode_encoders(enc, c))
        self._enc_counter[node_id] = (c + 1) & 0xF

    def send_status(self, status: MotorStatus) -> None:
        """Send one motor-driver status frame."""
        self.bus.send(codec.encode_motor_status(status))

    def send_heartbeat(self, node_id: int, role: NodeRole, state: int, uptime_ms: int) -> None:
        """Send a heartbeat of an emulated node (``role`` MOTOR_DRIVER, IMU or ENCODERS)."""
        self.bus.send(codec.encode_heartbeat(Heartbeat(node_id, role, int(state), int(uptime_ms))))

    def _handle(self, frame, got: list[MotorCommand]) -> None:
        if frame.is_error_frame:
            return
        node = frame.arbitration_id >> _SHIFT
        rx = self.receivers.get(node)
        if rx is None or frame.is_extended_id:
            self.foreign_frames += 1
            return
        msg = rx.accept(frame)
        if isinstance(msg, MotorCommand):
            self.last_command[node] = msg
            self.last_command_rx_s[node] = self._clock()
            got.append(msg)
        elif isinstance(msg, Heartbeat) and msg.role == NodeRole.FIRMWARE:
            self.firmware_heartbeats[node] = msg

    def recv_commands(self, timeout_s: float | None, until_all: bool = True,
                      nodes: Iterable[int] | None = None) -> list[MotorCommand]:
        """Receive motor commands.

        Parameters
        ----------
        timeout_s : float or None
            Deadline from now, s (0: only what is queued).
        until_all : bool
            Return as soon as every node has sent at least one valid command in
            this call (lockstep). When False, receive until the deadline
            (with ``timeout_s=0``: drain the queue).
        nodes : iterable of int, optional
            With ``until_all``, the nodes to wait for (default: all).

        Returns
        -------
        list of MotorCommand
            Valid commands in arrival order (possibly several per node, or none).

        Raises
        ------
        BusOffError, BusError
            From the bus.
        """
        got: list[MotorCommand] = []
        missing = set(self.node_ids if nodes is None else nodes) if until_all else None
        bus_recv = self.bus.recv
        clock = self._clock
        deadline = None if timeout_s is None else clock() + timeout_s
        while True:
            frame = bus_recv(_remaining(deadline, clock))
            if frame is None:
                return got
            n = len(got)
            self._handle(frame, got)
            if missing is not None and len(got) > n:
                missing.discard(got[-1].node_id)
                if not missing:
                    return got

    def queued_commands(self) -> list[tuple[MotorCommand, float]]:
        """Every valid motor command already queued, each with its frame's receive time (real time).

        Returns
        -------
        list of (MotorCommand, float)
            In arrival order; the time is the frame's ``timestamp_s`` (the interface's receive clock,
            epoch s: the kernel's on socketcan and udp_multicast).

        Raises
        ------
        BusOffError, BusError
            From the bus.
        """
        got: list[MotorCommand] = []
        out: list[tuple[MotorCommand, float]] = []
        bus_recv, handle = self.bus.recv, self._handle
        while (frame := bus_recv(0.0)) is not None:
            handle(frame, got)
            if len(got) > len(out):
                out.append((got[-1], frame.timestamp_s))
        return out

    def next_commands(self, timeout_s: float | None) -> tuple[list[MotorCommand], list[int]]:
        """The next command of every node, in each node's order (lockstep).

        A node's commands queue here until they are taken: a firmware that already answered the
        next step's sensors keeps that command for the next call.

        Parameters
        ----------
        timeout_s : float or None
            Deadline from now, s (0: only what is queued; None: forever).

        Returns
        -------
        commands : list of MotorCommand
            One per node that has one, in ``node_ids`` order.
        missing : list of int
            The nodes with no command by the deadline (their queues are left alone).

        Raises
        ------
        BusOffError, BusError
            From the bus.
        """
        queued = self._queued
        wanted = [n for n, q in queued.items() if not q]
        if wanted:
            for c in self.recv_commands(timeout_s, until_all=True, nodes=wanted):
                queued[c.node_id].append(c)
        missing = [n for n in self.node_ids if not queued[n]]
        return [queued[n].popleft() for n in self.node_ids if queued[n]], missing

    def health(self) -> BusHealth:
        """The bus's health snapshot."""
        return self.bus.health()
