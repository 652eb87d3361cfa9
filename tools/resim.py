"""Re-simulate a log: run each car's firmware shell again on its logged sensor frames.

``dualbeacon replay LOG.mcap --resim`` (:func:`tools.replay.resim`) uses this module.

Design
------
The firmware shell (:class:`firmware_py.firmware.CarShell`) is not changed; it
is given log-backed implementations of its two dependencies:

- :class:`LogCarIO` is a :class:`hal.car_io.CarIO` over a :class:`LogBus`: the
  bus hands out the logged raw frames (``/can/<channel>``) in log order, minus
  the frames this car's firmware sent itself (a real bus does not echo them,
  ``receive_own_messages=False``), so every frame goes through the very same
  decode, E2E check and encoder unwrapping as on the car; the motor commands
  the shell writes are encoded by ``hal.codec.encode_motor_command`` (through
  ``CarIO.write_motor``) and kept.
- :class:`LogLink` answers the shell's lockstep questions (``wait_for``,
  ``beacons_at``, ``reference_at``) from the logged ``/robot/<id>/beacon`` and
  ``/reference`` messages, by sequence number and sender timestamp.

The shell is then driven by the firmware's own ``start_up`` and
``run_lockstep`` (initial beacon, one ``cycle`` per logged sensor set) and
finally ``stop_motors``, as ``dualbeacon firmware`` does.

:func:`compare_commands` (pure) sets the commands against the logged
``MotorCommand`` frames of the same node. For a lockstep log they must be the
same bytes (CRC and rolling counter included); for a real-time log the timer
decided which beacons each step used, so only statistics are meaningful.

Pure parts: :class:`LogLink`, :class:`LogBus`, :func:`compare_commands`,
:func:`detect_lockstep`, :func:`format_report`, :func:`report_json`. I/O:
:func:`read_log`.
"""
from __future__ import annotations

import bisect
import json
import math
from dataclasses import asdict, dataclass, field
from typing import Any, Iterable, Mapping, Sequence

from comms.messages import Beacon, Reference, SafetyMode
from hal import codec
from hal.bus import BusHealth, PreparedFrame
from hal.car_io import CarIO
from hal.frames import Frame, MotorCommand, NodeRole
from base.errors import DualbeaconError, FrameRejected, LockstepTimeout, LogError
from base.config import Scenario

#: Arbitration-id command numbers of the frames a car's firmware sends itself.
MOTOR_COMMAND_CMD = codec.message_info(codec.MOTOR_COMMAND).command
FIRMWARE_HEARTBEAT_CMD = codec.message_info(codec.HEARTBEAT_BY_ROLE[NodeRole.FIRMWARE]).command
#: Sender timestamps above this are wall-clock (epoch) times, s: a real-time remote's references.
EPOCH_THRESHOLD_S = 1e6


# --------------------------------------------------------------------------- the log
@dataclass
class LoggedFrame:
    """One raw CAN frame of the log.

    Attributes
    ----------
    index : int
        Position among the log's raw CAN frames (receive order), from 0.
    log_time_ns : int
        Recorder's log time, ns.
    frame : Frame
        The frame (``timestamp_s`` = receive time, s).
    """

    index: int
    log_time_ns: int
    frame: Frame


@dataclass
class ResimLog:
    """What a re-simulation needs from a log.

    Attributes
    ----------
    path : str
    scenario : Scenario
        From the log's ``scenario`` metadata.
    frames : list of LoggedFrame
        Every raw CAN frame in receive (file) order.
    beacons : dict of str to list of Beacon
        Logged beacons per sender, in log order.
    references : list of Reference
        Logged references, in log order.
    loop_periods_s : list of float
        Every ``loop_period_s`` of the firmware telemetry (0 in lockstep), s.
    """

    path: str
    scenario: Scenario
    frames: list[LoggedFrame]
    beacons: dict[str, list[Beacon]]
    references: list[Reference]
    loop_periods_s: list[float] = field(default_factory=list)
    recorder_can_gaps: int | None = None     #: CAN frames the recorder counted as lost (None: no loss_summary)


def _scenario_from_metadata(path: str, meta: Mapping[str, str] | None) -> Scenario:
    import yaml

    from base.config import parse_scenario

    if not meta or not meta.get("yaml"):
        raise LogError(f"{path}: no 'scenario' metadata: not a dualbeacon run log (resim needs the scenario)")
    try:
        sc = parse_scenario(yaml.safe_load(meta["yaml"]), meta.get("source", path))
        return sc.with_overrides(float(meta["duration_s"]) if meta.get("duration_s") else None,
                                 int(meta["seed"]) if meta.get("seed") else None)
    except DualbeaconError as exc:
        raise LogError(f"{path}: the logged scenario is not valid: {exc}") from None
    except (ValueError, TypeError, yaml.YAMLError) as exc:
        raise LogError(f"{path}: the logged scenario cannot be read: {exc}") from None


def _beacon(d: Mapping[str, Any]) -> Beacon:
    mode = d.get("mode", "balancing")
    try:
        m = SafetyMode[str(mode).upper()]
    except KeyError:
        m = SafetyMode.BALANCING
    return Beacon(float(d["timestamp_s"]), str(d["sender"]), int(d["seq"]), float(d["x_m"]), float(d["v_m_s"]),
                  float(d["obs_x_m"]), float(d["obs_v_m_s"]), m)


def _reference(d: Mapping[str, Any]) -> Reference:
    return Reference(float(d["timestamp_s"]), int(d["seq"]), float(d["x_m"]), float(d["v_m_s"]),
                     float(d.get("a_m_s2", 0.0)))


def read_log(path: str) -> ResimLog:
    """Read the scenario, raw CAN frames, beacons, references and loop periods of a log.

    Parameters
    ----------
    path : str
        An MCAP file written by ``dualbeacon record`` (``dualbeacon sitl``).

    Returns
    -------
    ResimLog

    Raises
    ------
    LogError
        Missing or unreadable file, no scenario metadata, no raw CAN frames, damaged messages.
    """
    from tools.cmd_log import CAN_FRAME_SCHEMA, logged_frame, open_reader

    f, reader, summary = open_reader(path)
    with f:
        meta = None
        gaps: int | None = None
        try:
            for m in reader.iter_metadata():
                if m.name == "scenario":
                    meta = dict(m.metadata)
                elif m.name == "loss_summary":
                    try:
                        gaps = int(m.metadata.get("can_counter_gaps_total", "0"))
                    except ValueError:
                        gaps = None
        except Exception as exc:
            raise LogError(f"{path}: cannot read MCAP metadata ({exc})") from None
        sc = _scenario_from_metadata(path, meta)
        can_topics = {ch.topic for ch in summary.channels.values()
                      if summary.schemas.get(ch.schema_id) is not None
                      and summary.schemas[ch.schema_id].name == CAN_FRAME_SCHEMA}
        if not can_topics:
            raise LogError(f"{path}: no raw CAN frames (no dualbeacon.CanFrame channel): resim needs a SITL "
                           f"log from `dualbeacon sitl`, not a `dualbeacon sim` log")
        ids = set(sc.robot_ids)
        beacon_topics = {f"/robot/{r}/beacon" for r in ids}
        telem_topics = {f"/robot/{r}/telemetry" for r in ids}
        want = can_topics | beacon_topics | telem_topics | {"/reference"}
        topics = [ch.topic for ch in summary.channels.values() if ch.topic in want]
        frames: list[LoggedFrame] = []
        beacons: dict[str, list[Beacon]] = {r: [] for r in sc.robot_ids}
        refs: list[Reference] = []
        periods: list[float] = []
        try:
            # file order: the recorder writes the CAN tap's frames in the order it received them
            for _s, ch, msg in reader.iter_messages(topics=topics, log_time_order=False):
                d = json.loads(msg.data)
                t = ch.topic
                if t in can_topics:
                    frames.append(LoggedFrame(len(frames), msg.log_time, logged_frame(d, msg.log_time)))
                elif t in beacon_topics:
                    beacons[t.split("/")[2]].append(_beacon(d))
                elif t == "/reference":
                    refs.append(_reference(d))
                elif t in telem_topics and isinstance(d.get("loop_period_s"), (int, float)):
                    periods.append(float(d["loop_period_s"]))
        except (KeyError, ValueError, TypeError) as exc:
            raise LogError(f"{path}: a logged message is malformed ({type(exc).__name__}: {exc})") from None
        except Exception as exc:
            raise LogError(f"{path}: log is damaged ({exc}); try `dualbeacon log recover`") from None
    if not frames:
        raise LogError(f"{path}: no raw CAN frames in the {', '.join(sorted(can_topics))} channel(s)")
    return ResimLog(path, sc, frames, beacons, refs, periods, gaps)


def detect_lockstep(log: ResimLog) -> tuple[bool, str]:
    """Whether a log comes from a lockstep run, and the evidence.

    The firmware reports ``loop_period_s`` = 0 in lockstep (the plant paces it) and
    the measured period with the timer; a lockstep remote stamps the reference in
    simulated time, a real-time one in epoch time.

    Returns
    -------
    (bool, str)
        Lockstep?, and why that was concluded.
    """
    if log.loop_periods_s:
        if all(p == 0.0 for p in log.loop_periods_s):
            return True, f"lockstep: loop_period_s = 0 in all {len(log.loop_periods_s)} telemetry messages"
        return False, "real time: the firmware telemetry reports a timer loop period (loop_period_s > 0)"
    if log.references:
        if all(r.timestamp_s < EPOCH_THRESHOLD_S for r in log.references):
            return True, "lockstep: the reference is stamped in simulated time (no telemetry in the log)"
        return False, "real time: the reference is stamped in wall-clock time (no telemetry in the log)"
    return True, "assumed lockstep: the log has neither telemetry nor a reference to tell"


# --------------------------------------------------------------------------- log-backed dependencies
class LogBus:
    """A :class:`hal.bus.CanBus` stand-in that receives logged frames and keeps what is sent.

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

    def recv(self, timeout_s: float | None = None) -> Frame | None:
        """The next logged frame, or None when the log is exhausted (never waits)."""
        if self._next >= len(self._frames):
            return None
        lf = self._frames[self._next]
        self._next += 1
        self.position = lf.index
        self.rx_frames += 1
        if lf.frame.is_error_frame:
            self.error_frames += 1
        return lf.frame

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

    Duck-types :class:`comms.link.BeaconLink` for ``CarShell(..., lockstep=True)`` and
    ``firmware_py.firmware.start_up``.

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

    def publish_telemetry(self, telemetry: Any) -> None:
        """Count the telemetry the shell would have sent."""
        self.published_telemetry += 1

    def counters(self) -> dict[str, Any]:
        """Counts in the shape of :meth:`comms.link.BeaconLink.counters`."""
        return {"received": sum(len(d) for d in self._beacons.values()), "accepted": 0, "rejected": {},
                "reference_rejected": {}, "published": len(self.published_beacons),
                "telemetry_published": self.published_telemetry, "queue_drops": 0, "publish_errors": 0}

    def close(self) -> None:
        """Nothing to close."""


# --------------------------------------------------------------------------- comparison (pure)
@dataclass(frozen=True)
class CommandValue:
    """A motor command frame as bytes and decoded values."""

    data_hex: str
    torque_left_nm: float | None
    torque_right_nm: float | None
    enable: bool | None
    counter: int | None
    error: str | None = None      #: why it did not decode (e.g. ``bad_crc``)

    @classmethod
    def of(cls, frame: Frame) -> "CommandValue":
        data = bytes(frame.data)
        try:
            msg = codec.decode(frame)
        except FrameRejected as exc:
            return cls(data.hex(), None, None, None, data[1] & 0xF if len(data) > 1 else None, exc.reason)
        assert isinstance(msg, MotorCommand)
        return cls(data.hex(), msg.torque_left_nm, msg.torque_right_nm, msg.enable, codec.frame_counter(frame))

    def values(self) -> tuple[Any, Any, Any]:
        return self.torque_left_nm, self.torque_right_nm, self.enable

    def text(self) -> str:
        if self.error:
            return f"[{self.data_hex}] ({self.error})"
        return (f"L {self.torque_left_nm:+.4f} N·m, R {self.torque_right_nm:+.4f} N·m, "
                f"enable {int(bool(self.enable))}, counter {self.counter} [{self.data_hex}]")


@dataclass(frozen=True)
class Mismatch:
    """The first command that differs."""

    step: int                      #: control step k (0 = first), also the command's index
    t_s: float                     #: control time k / control_hz, s
    log_time_ns: int | None        #: when the logged command was recorded, ns
    logged: CommandValue | None    #: None: the log has no command there
    resim: CommandValue | None     #: None: the re-simulation made no command there
    bytes_differ: bool
    values_differ: bool


@dataclass
class RobotResult:
    """Re-simulation of one car, compared with its log.

    ``identical_bytes``/``identical_values`` count compared pairs whose payload
    bytes / decoded torques and enable agree.
    """

    robot: str
    node_id: int
    logged: int
    resim: int
    compared: int
    identical_bytes: int
    identical_values: int
    first_mismatch: Mismatch | None
    max_abs_dtorque_nm: float
    mean_abs_dtorque_nm: float
    enable_differs: int
    logged_enabled: int = 0              #: logged commands with the driver enabled (torque applied)
    steps: int = 0
    stopped: str | None = None           #: why the re-simulation stopped early, if it did
    rejected_frames: dict[str, int] = field(default_factory=dict)
    beacons_published: int = 0
    missing_beacons: int = 0             #: neighbour beacons a step wanted that the log lacks

    def exact(self) -> bool:
        """Every command identical, as many as logged, and the run completed."""
        return (self.stopped is None and self.logged == self.resim == self.compared == self.identical_bytes
                and self.compared > 0)


def compare_commands(logged: Sequence[tuple[Frame, int, int]], resim: Sequence[tuple[Frame, int]],
                     dt_s: float, lockstep: bool) -> dict[str, Any]:
    """Compare logged and re-simulated motor command frames of one car.

    Parameters
    ----------
    logged : sequence of (Frame, int, int)
        Logged commands: frame, log position (index among raw frames), log time ns.
    resim : sequence of (Frame, int)
        Re-simulated commands: frame, log position of the last frame read before it.
    dt_s : float
        Control period, s (for the mismatch's time).
    lockstep : bool
        Pair by index (lockstep: command k with command k). Otherwise pair each
        re-simulated command with the first logged one after its sensor frames.

    Returns
    -------
    dict
        ``compared``, ``identical_bytes``, ``identical_values``, ``first_mismatch``
        (:class:`Mismatch` or None), ``max_abs_dtorque_nm``, ``mean_abs_dtorque_nm``, ``enable_differs``,
        ``logged_enabled`` (logged commands with enable set).
    """
    pairs: list[tuple[int, int | None]] = []   # (resim index, logged index)
    if lockstep:
        pairs = [(i, i if i < len(logged) else None) for i in range(len(resim))]
    else:
        pos = [p for _, p, _ in logged]
        for i, (_, p) in enumerate(resim):
            j = bisect.bisect_right(pos, p)
            pairs.append((i, j if j < len(logged) else None))
    compared = same_bytes = same_values = enable_diff = 0
    enabled = sum(1 for f, _, _ in logged if CommandValue.of(f).enable)
    first: Mismatch | None = None
    dts: list[float] = []
    for i, j in pairs:
        r = CommandValue.of(resim[i][0])
        if j is None:
            if first is None and lockstep:
                first = Mismatch(i, i * dt_s, None, None, r, True, True)
            continue
        lf, _, t_ns = logged[j]
        lv = CommandValue.of(lf)
        compared += 1
        b_same = bytes(lf.data) == bytes(resim[i][0].data)
        v_same = lv.error is None and lv.values() == r.values()
        same_bytes += b_same
        same_values += v_same
        if lv.error is None and r.error is None:
            dts.append(max(abs(lv.torque_left_nm - r.torque_left_nm), abs(lv.torque_right_nm - r.torque_right_nm)))
            enable_diff += lv.enable != r.enable
        if first is None and not (b_same and v_same):
            first = Mismatch(i, i * dt_s, t_ns, lv, r, not b_same, not v_same)
    if lockstep and first is None and len(logged) > len(resim):
        k = len(resim)
        first = Mismatch(k, k * dt_s, logged[k][2], CommandValue.of(logged[k][0]), None, True, True)
    return {"compared": compared, "identical_bytes": same_bytes, "identical_values": same_values,
            "first_mismatch": first, "max_abs_dtorque_nm": max(dts) if dts else 0.0,
            "mean_abs_dtorque_nm": math.fsum(dts) / len(dts) if dts else 0.0, "enable_differs": enable_diff,
            "logged_enabled": enabled}


# --------------------------------------------------------------------------- driving the shell
def logged_commands(log: ResimLog, node_id: int) -> list[tuple[Frame, int, int]]:
    """The logged MotorCommand frames of ``node_id``: (frame, log position, log time ns), in order."""
    arb = node_id << codec.NODE_SHIFT | MOTOR_COMMAND_CMD
    return [(lf.frame, lf.index, lf.log_time_ns) for lf in log.frames
            if lf.frame.arbitration_id == arb and not lf.frame.is_extended_id and not lf.frame.is_error_frame]


def resim_robot(log: ResimLog, robot_id: str, lockstep: bool, timeout_s: float = 1.0) -> RobotResult:
    """Run one car's firmware shell on its logged sensor frames and compare its commands.

    Parameters
    ----------
    log : ResimLog
    robot_id : str
        A robot of the log's scenario.
    lockstep : bool
        Whether the log is from a lockstep run (exact comparison) or not (statistics).
    timeout_s : float, optional
        Bound passed to the shell, s (the log-backed link never waits).

    Returns
    -------
    RobotResult

    Raises
    ------
    LogError
        The robot is not in the scenario, or the log has no sensor frames of its node.
    """
    from firmware_py.firmware import CarShell, run_lockstep, start_up

    sc = log.scenario
    robot = next((r for r in sc.robots if r.id == robot_id), None)
    if robot is None:
        raise LogError(f"{log.path}: robot {robot_id!r} is not in the logged scenario {sc.name!r} "
                       f"(robots: {', '.join(sc.robot_ids)})")
    node = robot.node_id
    sensor_cmds = {codec.message_info(codec.IMU).command, codec.message_info(codec.ENCODERS).command}
    if not any(lf.frame.arbitration_id >> codec.NODE_SHIFT == node
               and lf.frame.arbitration_id & codec.COMMAND_MASK in sensor_cmds for lf in log.frames):
        raise LogError(f"{log.path}: no IMU/encoder frames of car {robot_id} (node {node}) in the log")
    io = LogCarIO(log.frames, node)
    link = LogLink(robot_id, sc.topology.hears(sc.robot_ids)[robot_id], sc.robot_ids, log.beacons, log.references)
    shell = CarShell(sc, robot_id, io, link, lockstep=True, lockstep_timeout_s=timeout_s)
    shell.arm_request = True                         # the SITL launcher starts every firmware with --arm
    steps = int(round(sc.duration_s * sc.rates.control_hz))
    stop = [False]
    stopped = None
    try:
        first = start_up(shell, link, timeout_s, set(), stop)
        run_lockstep(shell, steps, timeout_s, stop, first)
    except LockstepTimeout as exc:
        stopped = f"re-simulation stopped at step {shell.k}: {exc} (not in the log)"
    finally:
        shell.stop_motors()                          # as `dualbeacon firmware` does on exit
    logged = logged_commands(log, node)
    got = io.commands
    cmp = compare_commands(logged, got, shell.dt, lockstep)
    return RobotResult(robot_id, node, len(logged), len(got), cmp["compared"], cmp["identical_bytes"],
                       cmp["identical_values"], cmp["first_mismatch"], cmp["max_abs_dtorque_nm"],
                       cmp["mean_abs_dtorque_nm"], cmp["enable_differs"], cmp["logged_enabled"], shell.k, stopped,
                       {k: v for k, v in io.rejected.items() if v}, len(link.published_beacons),
                       link.missing_beacons)


@dataclass
class ResimReport:
    """A whole log's re-simulation."""

    path: str
    scenario: str
    lockstep: bool
    basis: str
    robots: list[RobotResult]
    recorder_can_gaps: int | None = None

    def ok(self) -> bool:
        """Lockstep: every car exact. Real time: always (exact agreement is not expected)."""
        return all(r.exact() for r in self.robots) if self.lockstep else True


def resim_log(path: str, robot: str | None = None) -> ResimReport:
    """Re-simulate every car of a log (or one) and compare its motor commands.

    Raises
    ------
    LogError
        See :func:`read_log` and :func:`resim_robot`.
    """
    log = read_log(path)
    ids = log.scenario.robot_ids
    if robot is not None and robot not in ids:
        raise LogError(f"{path}: robot {robot!r} is not in the logged scenario {log.scenario.name!r} "
                       f"(robots: {', '.join(ids)})")
    lockstep, basis = detect_lockstep(log)
    results = [resim_robot(log, r, lockstep) for r in ([robot] if robot else ids)]
    return ResimReport(path, log.scenario.name, lockstep, basis, results, log.recorder_can_gaps)


# --------------------------------------------------------------------------- output (pure)
def _t_iso(t_ns: int | None) -> str:
    if t_ns is None:
        return "-"
    import datetime as _dt

    return _dt.datetime.fromtimestamp(t_ns / 1e9, _dt.timezone.utc).strftime("%H:%M:%S.%f")[:-3] + " UTC"


def format_report(rep: ResimReport) -> str:
    """The per-car table and verdict, as printed by ``dualbeacon replay --resim``."""
    lines = [f"dualbeacon replay --resim: {rep.path} (scenario {rep.scenario})",
             f"  {rep.basis}"]
    if rep.lockstep:
        lines.append("  lockstep log: every motor command must agree exactly (payload bytes, CRC and counter "
                     "included; decoded torques and enable too)")
    else:
        lines.append("  real-time log: exact agreement is NOT expected (the timer decided which beacons and "
                     "sensor sets each step used); differences are reported as statistics")
    if rep.recorder_can_gaps:
        lines.append(f"  the recorder lost {rep.recorder_can_gaps} CAN frame(s) in this log (counter gaps in its "
                     f"loss_summary): the cars' inputs are incomplete, so agreement ends where frames are missing")
    head = ("robot", "node", "logged", "resim", "compared", "same bytes", "same values", "max |dT| N·m",
            "first mismatch")
    rows = []
    for r in rep.robots:
        fm = r.first_mismatch
        rows.append((r.robot, str(r.node_id), str(r.logged), str(r.resim), str(r.compared), str(r.identical_bytes),
                     str(r.identical_values), f"{r.max_abs_dtorque_nm:.4f}",
                     "-" if fm is None else f"step {fm.step} (t = {fm.t_s:.3f} s)"))
    w = [max(len(h), *(len(row[i]) for row in rows)) if rows else len(h) for i, h in enumerate(head)]
    lines.append(("  " + "  ".join(h.ljust(w[i]) for i, h in enumerate(head))).rstrip())
    for row in rows:
        lines.append(("  " + "  ".join(c.ljust(w[i]) for i, c in enumerate(row))).rstrip())
    for r in rep.robots:
        if r.stopped:
            lines.append(f"  {r.robot}: {r.stopped}")
        if r.missing_beacons:
            lines.append(f"  {r.robot}: {r.missing_beacons} neighbour beacon(s) a step used are not in the log "
                         f"(recorder loss?): the car was re-simulated without them, as the firmware would be")
        if r.rejected_frames:
            lines.append(f"  {r.robot}: frames rejected by the E2E check: {r.rejected_frames}")
        fm = r.first_mismatch
        if fm is not None and rep.lockstep:
            what = "bytes and values" if fm.bytes_differ and fm.values_differ else \
                "bytes only (same torques and enable)" if fm.bytes_differ else "values"
            lines.append(f"  {r.robot}: first mismatch at step {fm.step}, t = {fm.t_s:.3f} s (logged at "
                         f"{_t_iso(fm.log_time_ns)}): {what} differ")
            lines.append(f"      logged: {fm.logged.text() if fm.logged else '(none: the log has no command here)'}")
            lines.append(f"      resim:  {fm.resim.text() if fm.resim else '(none: the re-simulation ended)'}")
        if not rep.lockstep:
            lines.append(f"  {r.robot}: mean |dT| {r.mean_abs_dtorque_nm:.4f} N·m, max |dT| "
                         f"{r.max_abs_dtorque_nm:.4f} N·m, enable differs in {r.enable_differs} of {r.compared}")
    if rep.lockstep:
        lines.append("resim: EXACT: every motor command identical" if rep.ok()
                     else "resim: MISMATCH: the re-simulated commands differ from the log")
    else:
        lines.append("resim: done (real-time log: statistics only)")
    return "\n".join(lines)


def report_json(rep: ResimReport) -> dict[str, Any]:
    """The report as a JSON-able dict (``dualbeacon replay --resim --json``)."""
    robots = []
    for r in rep.robots:
        d = asdict(r)
        d["exact"] = r.exact()
        robots.append(d)
    return {"log": rep.path, "scenario": rep.scenario, "lockstep": rep.lockstep, "basis": rep.basis,
            "exact_expected": rep.lockstep, "recorder_can_gaps": rep.recorder_can_gaps, "ok": rep.ok(),
            "robots": robots}
