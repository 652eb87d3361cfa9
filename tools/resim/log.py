"""Reading a run log for re-simulation: its scenario, raw CAN frames, beacons, references, loop periods.

Pure parts: :func:`detect_lockstep`. I/O: :func:`read_log`.
"""
from __future__ import annotations

import json
from dataclasses import dataclass, field
from typing import Any, Mapping

from base.errors import DualbeaconError, LogError
from comms.messages import Beacon, Reference, SafetyMode
from hal import codec
from hal.frames import Frame, NodeRole
from base.config import Scenario

#: Arbitration-id command numbers of the frames a car's firmware sends itself.
MOTOR_COMMAND_CMD = codec.message_info(codec.MOTOR_COMMAND).command
FIRMWARE_HEARTBEAT_CMD = codec.message_info(codec.HEARTBEAT_BY_ROLE[NodeRole.FIRMWARE]).command
#: Sender timestamps above this are wall-clock (epoch) times, s: a real-time remote's references.
EPOCH_THRESHOLD_S = 1e6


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


def logged_commands(log: ResimLog, node_id: int) -> list[tuple[Frame, int, int]]:
    """The logged MotorCommand frames of ``node_id``: (frame, log position, log time ns), in order."""
    arb = node_id << codec.NODE_SHIFT | MOTOR_COMMAND_CMD
    return [(lf.frame, lf.index, lf.log_time_ns) for lf in log.frames
            if lf.frame.arbitration_id == arb and not lf.frame.is_extended_id and not lf.frame.is_error_frame]
