"""The re-simulation's log-backed stand-ins for the firmware shell's dependencies.

- :class:`LogBus` is a :class:`hal.car_io.FrameBus`: it hands out the logged raw frames in log order
  and keeps what is sent.
- :class:`LogCarIO` is :class:`hal.car_io.CarIO` itself over a :class:`LogBus` (so a
  :class:`hal.car_io.FirmwareIO`): every frame goes through the very same decode, E2E check and
  encoder unwrapping as on the car, and the commands are encoded as on the car.
- :class:`LogLink` is a :class:`firmware_py.link_port.LockstepLink` answered from the logged beacons
  and references, by sequence number and sender timestamp.
"""
from __future__ import annotations

import bisect
from typing import Any, Iterable, Mapping, Sequence

from comms.messages import Beacon, Reference, Telemetry
from hal import codec
from hal.bus import BusHealth, PreparedFrame
from hal.car_io import CarIO
from hal.frames import Frame
from tools.resim.log import FIRMWARE_HEARTBEAT_CMD, MOTOR_COMMAND_CMD, LoggedFrame


class LogBus:
    """A :class:`hal.car_io.FrameBus` that receives logged frames and keeps what is sent.

    Parameters
    ----------
    frames : iterable of LoggedFrame
        The frames to hand out, in order (already without the receiver's own frames).
    channel : str
        A name for messages.

    Attributes
    ----------
    position : int
        ``index`` of the last frame handed out (-1 before the first).
    sent : list of tuple of (Frame, int)
        Every sent frame with :attr:`position` at the time it was sent.
    error_frames : int
        Error frames handed out.
    """

    interface = "log"

    def __init__(self, frames: Iterable[LoggedFrame], channel: str = "log") -> None:
        self._frames = list(frames)
        self._next = 0
        self.channel = channel
        self.position = -1
        self.sent: list[tuple[Frame, int]] = []
        self.error_frames = 0
        self.rx_frames = 0
        self.reason = "re-simulation from a log"
        self._filters: tuple[tuple[int, int], ...] = ()

    def recv(self, timeout_s: float | None = 0.0) -> Frame | None:
        """The next logged frame that passes the filters, or None when the log is exhausted (never waits)."""
        while self._next < len(self._frames):
            lf = self._frames[self._next]
            self._next += 1
            self.position = lf.index
            if self._filtered_out(lf.frame):
                continue
            self.rx_frames += 1
            if lf.frame.is_error_frame:
                self.error_frames += 1
            return lf.frame
        return None

    def set_filters(self, filters: Sequence[tuple[int, int]] | None) -> None:
        """As :meth:`hal.bus.CanBus.set_filters`: only standard-id frames matching a ``(can_id, can_mask)``
        pass (extended-id and error frames always do); None or empty passes everything."""
        self._filters = tuple((int(i) & int(m), int(m)) for i, m in filters or ())

    def _filtered_out(self, frame: Frame) -> bool:
        if not self._filters or frame.is_extended_id or frame.is_error_frame:
            return False
        return not any(frame.arbitration_id & m == i for i, m in self._filters)

    def send(self, frame: Frame) -> None:
        """Keep a sent frame (with the log position it was sent at)."""
        self.sent.append((frame, self.position))

    def prepare(self, frame: Frame) -> PreparedFrame:
        """As :meth:`hal.bus.CanBus.prepare`: the frame, for :meth:`send_prepared`."""
        return PreparedFrame(frame, frame)

    def send_prepared(self, prepared: PreparedFrame) -> None:
        """Keep a prepared frame as :meth:`send` keeps a frame."""
        self.send(prepared.frame)

    def health(self) -> BusHealth:
        """Always active (bus-off in a log is not re-enacted); error frames counted."""
        return BusHealth("active", self.error_frames, 0, 0, False, None, len(self.sent), self.rx_frames)

    def close(self) -> None:
        """Nothing to close."""


class LogCarIO(CarIO):
    """:class:`hal.car_io.CarIO` over a :class:`LogBus`: the firmware's HAL, fed from a log.

    Decoding, the E2E check (CRC, rolling counter), encoder unwrapping, the motor
    command's encoding and rolling counter are CarIO's own, unchanged.

    Parameters
    ----------
    frames : sequence of LoggedFrame
        Every raw frame of the log; this car's own output frames (MotorCommand,
        HeartbeatFirmware of ``node_id``) are left out, as a bus does not echo them.
    node_id : int
        The car's node id, 1..63.
    """

    def __init__(self, frames: Sequence[LoggedFrame], node_id: int) -> None:
        own = {node_id << codec.NODE_SHIFT | MOTOR_COMMAND_CMD, node_id << codec.NODE_SHIFT | FIRMWARE_HEARTBEAT_CMD}
        feed = [lf for lf in frames if lf.frame.is_error_frame or lf.frame.is_extended_id
                or lf.frame.arbitration_id not in own]
        super().__init__(LogBus(feed), node_id, clock=lambda: 0.0)
        self.log_bus: LogBus = self.bus  # type: ignore[assignment]

    @property
    def commands(self) -> list[tuple[Frame, int]]:
        """The motor command frames written, each with the log position of the last frame read before it."""
        arb = self.node_id << codec.NODE_SHIFT | MOTOR_COMMAND_CMD
        return [(f, p) for f, p in self.log_bus.sent if f.arbitration_id == arb]

    @property
    def heartbeats_sent(self) -> int:
        """Firmware heartbeats the shell sent (not compared: they carry wall-clock uptime)."""
        arb = self.node_id << codec.NODE_SHIFT | FIRMWARE_HEARTBEAT_CMD
        return sum(1 for f, _ in self.log_bus.sent if f.arbitration_id == arb)


class LogLink:
    """The shell's beacon link in lockstep, answered from logged beacons and references.

    A :class:`firmware_py.link_port.LockstepLink` (as :class:`comms.link.BeaconLink` is), for
    ``CarShell(..., lockstep=True)`` and ``firmware_py.loops.start_up``.

    Parameters
    ----------
    robot_id : str
        The car being re-simulated.
    hears : iterable of str
        The neighbours it hears.
    peers : iterable of str
        Every car of the scenario (all taken as present).
    beacons : mapping of str to iterable of Beacon
        Logged beacons per sender (the first one logged per sequence number counts,
        as the link's validator rejects repeats).
    references : iterable of Reference
        Logged references (per sender timestamp the last one logged counts, as in the link).
    reference_timeout_s : float, optional
        As :class:`comms.link.BeaconLink`, s.
    """

    def __init__(self, robot_id: str, hears: Iterable[str], peers: Iterable[str],
                 beacons: Mapping[str, Iterable[Beacon]], references: Iterable[Reference],
                 reference_timeout_s: float = 1.5) -> None:
        self.robot_id = robot_id
        self.hears = tuple(hears)
        self._peers = set(peers) - {robot_id}
        self.reference_timeout_s = float(reference_timeout_s)
        self._beacons: dict[str, dict[int, Beacon]] = {}
        for r in self.hears:
            by_seq: dict[int, Beacon] = {}
            for b in beacons.get(r, ()):
                by_seq.setdefault(b.seq, b)
            self._beacons[r] = by_seq
        self._max_seq = {r: max(d) if d else -1 for r, d in self._beacons.items()}
        by_ts: dict[float, Reference] = {}
        for ref in references:
            by_ts[ref.timestamp_s] = ref
        self._ref_ts = sorted(by_ts)
        self._refs = [by_ts[t] for t in self._ref_ts]
        self.published_beacons: list[Beacon] = []
        self.published_telemetry = 0
        self.waits = 0
        self.misses = 0
        self.missing_beacons = 0     #: wanted beacons (step, neighbour) the log does not hold

    def now(self) -> float:
        """The link clock, s (re-simulation has no clock: 0)."""
        return 0.0

    def alive_peers(self) -> set[str]:
        """Every other car of the scenario (they were all present in the logged run)."""
        return set(self._peers)

    def wait_for(self, seq_by_robot: Mapping[str, int], timeout_s: float) -> bool:
        """True when each listed neighbour has a logged beacon with ``seq >=`` the given one (never waits)."""
        unknown = set(seq_by_robot) - set(self.hears)
        if unknown:
            raise ValueError(f"{self.robot_id} does not hear {sorted(unknown)}")
        self.waits += 1
        ok = all(self._max_seq[r] >= s for r, s in seq_by_robot.items())
        self.misses += not ok
        return ok

    def beacons_at(self, seq_by_robot: Mapping[str, int]) -> dict[str, Beacon]:
        """The logged beacons with exactly these sequence numbers, where logged."""
        out: dict[str, Beacon] = {}
        for r, s in seq_by_robot.items():
            b = self._beacons.get(r, {}).get(s)
            if b is not None:
                out[r] = b
            else:
                self.missing_beacons += 1
        return out

    def reference_at(self, t_s: float) -> Reference | None:
        """The logged reference with the latest sender timestamp at or before ``t_s`` [s]."""
        i = bisect.bisect_right(self._ref_ts, t_s)
        return self._refs[i - 1] if i else None

    def wait_reference(self, timeout_s: float) -> bool:
        """True when the log holds any reference (never waits)."""
        return bool(self._refs)

    def reference_received(self) -> tuple[Reference, float] | None:
        """The last logged reference, "received" at its own timestamp (timer mode is not re-simulated)."""
        return (self._refs[-1], self._refs[-1].timestamp_s) if self._refs else None

    def publish_beacon(self, beacon: Beacon) -> None:
        """Keep the beacon the shell would have sent."""
        self.published_beacons.append(beacon)

    def publish_telemetry(self, telemetry: Telemetry) -> None:
        """Count the telemetry the shell would have sent."""
        self.published_telemetry += 1

    def counters(self) -> dict[str, Any]:
        """Counts in the shape of :meth:`comms.link.BeaconLink.counters`."""
        return {"received": sum(len(d) for d in self._beacons.values()), "accepted": 0, "rejected": {},
                "reference_rejected": {}, "published": len(self.published_beacons),
                "telemetry_published": self.published_telemetry, "queue_drops": 0, "publish_errors": 0}

    def close(self) -> None:
        """Nothing to close."""
