"""The recorder's core: received CAN frames, Zenoh samples and plant truth become MCAP messages.

What is written
---------------
======================================  ================================================
``/can/<channel>``                      every raw frame (``dualbeacon.CanFrame``)
``/robot/<id>/<kind>``                  DBC-decoded frames: imu, motor_cmd, encoders,
                                        motor_status, heartbeat (field ``node`` says which)
``/can/decode_errors``                  frames that failed decoding, with running totals
``/robot/<id>/beacon``                  Zenoh beacons
``/robot/<id>/telemetry``               firmware telemetry
``/reference``                          the remote's reference
``/zenoh/rejected``                     beacons and references refused (bad tag, replay, ...) and why
``/plant/<id>/state``                   plant ground truth (:meth:`Recorder.on_plant_state`)
``/viz/scene``, ``/tf``                 fleet 3D view (:meth:`Recorder.tick`)
``/formation/gaps``                     ``gap_<A>_<B>_m`` between consecutive cars
``/events``                             mode changes, faults, degraded neighbours, gaps
======================================  ================================================

In a secured run, each logged beacon and reference carries ``signed_trailer_b64``: the tag and
signed head its sender appended (:mod:`comms.auth`), so ``dualbeacon replay --resim`` re-encodes the
logged fields and verifies them with the run's keys (37 bytes a beacon, not the whole payload).

Robot ids: CAN node ids map to robot ids through the scenario's robots
(``node_id``); an unknown node is named ``node<N>``.
"""
from __future__ import annotations

import base64
import json
import threading
import time
from typing import TYPE_CHECKING, Any, Callable, Mapping, Union

from base.errors import BeaconRejected, FrameRejected, ProtocolError
from comms import auth
from comms import messages as zm
from hal import codec
from hal.frames import Frame
from tools import foxglove as fx
from tools import schemas
from tools.recorder.fleet_view import FleetView
from tools.recorder.loss import LossAccounting, SeqTrack, lost_total

if TYPE_CHECKING:
    from tools.mcaplog import AsyncMcapLog
    from tools.recorder.tee import TeeLog

__all__ = ["Recorder", "publish_ns"]

KIND_BY_MESSAGE = schemas.KIND_BY_MESSAGE
HEARTBEAT_NODE = schemas.HEARTBEAT_NODE
_MODE_NAMES = {m: m.name.lower() for m in zm.SafetyMode}  # as written in beacon and telemetry messages
_MAX_CACHED_KEYS = 4096  # Zenoh keys whose parse is cached (a flood of distinct keys is not cached)
RecordingLog = Union["AsyncMcapLog", "TeeLog"]
#: Rejections of one reason that also become an ``/events`` entry (all of them are in ``/zenoh/rejected``).
REJECTED_EVENTS = 20


def publish_ns(timestamp_s: float) -> int:
    """A sender's timestamp as an MCAP publish time: clamped to [0, 2^63) (a sender's clock is not trusted)."""
    if not (timestamp_s == timestamp_s) or timestamp_s <= 0.0:  # NaN or negative
        return 0
    return min(int(timestamp_s * 1e9), (1 << 63) - 1)


class Recorder:
    """Turns received frames and samples into MCAP messages (thread safe per source).

    Parameters
    ----------
    log : AsyncMcapLog or TeeLog
        Where to write (the recorder does not close it; :meth:`finish` writes
        the loss summary).
    robots : mapping of int to str, optional
        CAN node id -> robot id.
    offsets_m : mapping of str to float, optional
        Robot id -> formation offset, m (for ``error_<A>_<B>_m`` in ``/formation/gaps``).
    order : list of str, optional
        Robot order for the 3D view and the gaps (default: as first seen); see :class:`FleetView`.
    clock_ns : callable, optional
        Log-time source, ns (default ``time.time_ns``).
    """

    def __init__(self, log: RecordingLog, robots: Mapping[int, str] | None = None,
                 offsets_m: Mapping[str, float] | None = None, order: list[str] | None = None,
                 clock_ns: Callable[[], int] = time.time_ns) -> None:
        self.robots = dict(robots or {})
        self.view = FleetView(order, offsets_m)
        self.clock_ns = clock_ns
        self.loss = LossAccounting()
        self.guard: Any = None  # a comms.auth.Guard: beacons and references are verified before they are logged
        # CAN accounting is updated without a lock: feed on_can_frame from one thread (one CanTap).
        self._zen_lock = threading.Lock()
        self._mode: dict[str, str] = {}
        self._missing: dict[str, tuple[str, ...]] = {}
        self._driver_state: dict[tuple[str, str], tuple] = {}
        self._key_kinds: dict[str, str] = {}  # Zenoh key -> its kind (comms.messages.parse_key)
        self.log = log  # also sets up the per-file topic caches
        self._decoded_schema: dict[str, tuple[str, dict]] = {}
        for m in codec.DB.messages:
            kind = KIND_BY_MESSAGE.get(m.name, m.name)
            if kind not in self._decoded_schema:
                self._decoded_schema[kind] = (schemas.heartbeat(m) if kind == "heartbeat"
                                              else schemas.decoded_frame(m))

    @property
    def log(self) -> RecordingLog:
        """The file being written. Assigning another one (the next part of a recording, from
        :func:`tools.recorder.output.open_recording`) registers every channel again in it; close the
        old one after the assignment. Loss accounting and fleet state carry over."""
        return self._log

    @log.setter
    def log(self, log: RecordingLog) -> None:
        self._log = log
        self._registered: set[str] = set()
        self._raw_topics: dict[str, str] = {}  # channel -> /can/<channel>
        self._topics: dict[tuple[str, str], str] = {}  # (beacon | telemetry, robot) -> topic
        self._routes: dict[int, tuple] = {}  # arbitration id -> Recorder._route(...)

    def robot_name(self, node_id: int) -> str:
        return self.robots.get(node_id) or f"node{node_id}"

    def _channel(self, topic: str, schema_fn: Callable[[], tuple[str, Any]]) -> None:
        if topic not in self._registered:
            self.log.add_channel(topic, *schema_fn())
            self._registered.add(topic)

    def event(self, t_ns: int, level: int, message: str, name: str = "recorder") -> None:
        """Write one ``/events`` entry (foxglove.Log)."""
        self.log.write("/events", t_ns, fx.log_event(t_ns, level, message, name))

    # -- CAN ------------------------------------------------------------------------
    def on_can_frame(self, frame: Frame, recv_ns: int | None = None) -> None:
        """Log one received frame raw and decoded, and account for it (call from one thread).

        Parameters
        ----------
        frame : Frame
            As received (``timestamp_s`` = interface receive time, s).
        recv_ns : int, optional
            Log time, ns (default: the frame's timestamp, else now).
        """
        ts = frame.timestamp_s
        t_ns = recv_ns if recv_ns is not None else (int(ts * 1e9) if ts else self.clock_ns())
        chan = frame.channel or "can"
        data = bytes(frame.data)
        arb = frame.arbitration_id
        raw_topic = self._raw_topics.get(chan)
        if raw_topic is None:
            raw_topic = self._raw_topics[chan] = f"/can/{chan}"
            self._channel(raw_topic, schemas.can_frame)
        write = self.log.write
        data_hex = data.hex()
        write(raw_topic, t_ns, {
            "timestamp_s": ts, "channel": chan, "arbitration_id": arb,
            "is_extended_id": frame.is_extended_id, "is_error_frame": frame.is_error_frame,
            "is_remote_frame": frame.is_remote_frame, "dlc": frame.length, "data_hex": data_hex,
            "data": list(data)})
        if frame.is_error_frame:
            self.loss.error_frames += 1
            self.event(t_ns, fx.ERROR, f"CAN error frame on {chan}: class 0x{arb:x} data {data_hex}", "can")
            return
        node = arb >> codec.NODE_SHIFT if not frame.is_extended_id else 0
        counts = self.loss.can_frames
        counts[node] = counts.get(node, 0) + 1
        try:
            info, sig = codec.decode_signals(frame)  # id, flags, length and E2E CRC checks; cantools' values
        except (FrameRejected, KeyError, ValueError) as exc:
            reason = getattr(exc, "reason", type(exc).__name__)
            self.loss.decode_errors[reason] = self.loss.decode_errors.get(reason, 0) + 1
            total = sum(self.loss.decode_errors.values())
            self._channel("/can/decode_errors", schemas.decode_error)
            write("/can/decode_errors", t_ns, {
                "timestamp_s": ts, "channel": chan, "arbitration_id": arb, "data_hex": data_hex,
                "reason": reason, "detail": str(exc), "errors_total": total})
            return
        route = self._routes.get(arb)
        if route is None:
            route = self._route(arb, node, info.name)
        topic, robot, name, hb_node, faults = route
        msg = {"timestamp_s": ts, "arbitration_id": arb, "message": name, **sig}
        if hb_node is not None:
            msg["node"] = hb_node
        write(topic, t_ns, msg)
        if "counter" in sig:  # E2E rolling counter: 4 bits, per arbitration id
            tr = self.loss.can_counters.get(arb)
            if tr is None:
                tr = self.loss.can_counters[arb] = SeqTrack()
            counter = sig["counter"]
            missing = tr.see(counter, modulo=16)
            if missing:
                self.event(t_ns, fx.WARNING, f"{robot} {name}: {missing} frame(s) missing before counter "
                           f"{counter}", "recorder")
        if faults is not None:
            self._state_events(t_ns, robot, name, sig, faults)

    def _route(self, arb: int, node: int, name: str) -> tuple[str, str, str, str | None, tuple[str, ...] | None]:
        """Where the decoded frames of one arbitration id go (worked out once, then cached).

        Returns
        -------
        tuple
            ``(topic, robot, message name, heartbeat node or None, fault signal names or None)``;
            the last is None for messages that raise no state events.
        """
        robot = self.robot_name(node)
        kind = KIND_BY_MESSAGE.get(name, name)
        topic = f"/robot/{robot}/{kind}"
        self._channel(topic, lambda: self._decoded_schema[kind])
        faults = None
        if kind in ("motor_status", "heartbeat"):
            faults = tuple(s for s in codec.MESSAGES[name].signals if s.startswith("fault_"))
        route = (topic, robot, name, HEARTBEAT_NODE[name] if kind == "heartbeat" else None, faults)
        self._routes[arb] = route
        return route

    def _state_events(self, t_ns: int, robot: str, name: str, sig: Mapping[str, Any],
                      fault_names: tuple[str, ...]) -> None:
        key = (robot, name)
        faults = tuple(k for k in fault_names if sig[k])
        now = (sig.get("state"), faults)
        before = self._driver_state.get(key)
        self._driver_state[key] = now
        if before is None or before == now:
            return
        level = fx.ERROR if faults else fx.INFO
        extra = f", faults {', '.join(f[6:] for f in faults)}" if faults else ""
        self.event(t_ns, level, f"{robot} {name}: state {before[0]} -> {now[0]}{extra}", f"robot/{robot}")

    # -- Zenoh ----------------------------------------------------------------------
    def on_zenoh(self, key: str, payload: bytes, recv_ns: int | None = None) -> None:
        """Decode and log one Zenoh sample (beacon, reference, telemetry) and account for it."""
        t_ns = recv_ns if recv_ns is not None else self.clock_ns()
        kind = self._key_kinds.get(key)
        if kind is None:
            try:
                kind = zm.parse_key(key)[1]
            except ProtocolError:
                with self._zen_lock:
                    self.loss.zenoh_unknown_keys += 1
                return
            if len(self._key_kinds) < _MAX_CACHED_KEYS:
                self._key_kinds[key] = kind
        raw, trailer = payload, None
        try:
            if self.guard is not None and kind in ("beacon", "reference", "command"):
                payload = self.guard.open(key, payload)
                trailer = base64.b64encode(raw[len(payload):]).decode("ascii")
            if kind == "telemetry":
                t = zm.decode_telemetry(payload, key)
                rid = t.robot_id
                mode = _MODE_NAMES.get(t.mode) or t.mode.name.lower()
                missing = t.missing_ids
                d = {"timestamp_s": t.timestamp_s, "mode": mode, **t.fields, "seq": t.seq,
                     "missing_neighbours": list(missing),
                     "degraded": t.mode == zm.SafetyMode.DEGRADED or bool(missing), "version": zm.VERSION}
                self._seq(t_ns, f"telemetry/{rid}", t.seq)
                topic = self._topics.get(("telemetry", rid)) or self._zenoh_topic("telemetry", rid)
                self.log.write(topic, t_ns, d, publish_ns(t.timestamp_s))
                self.view.telemetry[rid] = d
                self._mode_events(t_ns, rid, mode, tuple(missing))
            elif kind == "beacon":
                b = zm.decode_beacon(payload, key)
                rid = b.robot_id
                mode = _MODE_NAMES.get(b.mode) or b.mode.name.lower()
                d = {"timestamp_s": b.timestamp_s, "sender": rid, "seq": b.seq, "x_m": b.x_m,
                     "v_m_s": b.v_m_s, "obs_x_m": b.obs_x_m, "obs_v_m_s": b.obs_v_m_s,
                     "mode": mode, "version": zm.VERSION}
                if trailer is not None:
                    d["signed_trailer_b64"] = trailer
                self._seq(t_ns, f"beacon/{rid}", b.seq)
                topic = self._topics.get(("beacon", rid)) or self._zenoh_topic("beacon", rid)
                self.log.write(topic, t_ns, d, publish_ns(b.timestamp_s))
                self.view.beacon[rid] = d
                self._mode_events(t_ns, rid, mode, None)
            elif kind == "reference":
                r = zm.decode_reference(payload, key)
                self._seq(t_ns, "reference", r.seq)
                self._channel("/reference", schemas.reference)
                d = {"timestamp_s": r.timestamp_s, "seq": r.seq, "x_m": r.x_m, "v_m_s": r.v_m_s,
                     "a_m_s2": r.a_m_s2, "version": zm.VERSION}
                if trailer is not None:
                    d["signed_trailer_b64"] = trailer
                self.log.write("/reference", t_ns, d, publish_ns(r.timestamp_s))
            elif kind == "plant":  # the SITL plant's ground truth of every car, a few steps a message
                batch = zm.decode_plant_truth_batch(payload)
                for pt, sampled_s in zip(batch.steps, batch.sampled_s):
                    self._seq(t_ns, "plant", pt.seq)
                    # logged when the plant sampled it (a step waits for its batch), never after its arrival
                    step_ns = min(int(sampled_s * 1e9), t_ns)
                    for car in pt.cars:
                        self.on_plant_state(car.robot_id, {"timestamp_s": pt.timestamp_s, **car.fields()}, step_ns)
            elif kind == "command":  # the remote's fleet commands, as events (heartbeats are not logged)
                c = zm.decode_command(payload[:zm.COMMAND_STRUCT.size] if self.guard is None else payload, key)
                if c.command != zm.CommandKind.HEARTBEAT:
                    self.event(t_ns, fx.WARNING, f"command {c.command.name} to {c.target} (seq {c.seq})", "remote")
            else:  # alive tokens and acks are not logged as data
                return
        except BeaconRejected as exc:
            with self._zen_lock:
                self.loss.zenoh_rejected[exc.reason] = self.loss.zenoh_rejected.get(exc.reason, 0) + 1
                total = sum(self.loss.zenoh_rejected.values())
            self._rejected(t_ns, key, raw, exc, total)

    def _rejected(self, t_ns: int, key: str, raw: bytes, exc: BeaconRejected, total: int) -> None:
        """One ``/zenoh/rejected`` entry, and an event for the first few of each reason (a flood stays one topic)."""
        try:
            claimed = auth.split(raw).sender
        except BeaconRejected:
            claimed = ""
        self._channel("/zenoh/rejected", schemas.zenoh_rejected)
        self.log.write("/zenoh/rejected", t_ns, {
            "timestamp_s": t_ns / 1e9, "key": key, "sender_claimed": claimed, "reason": exc.reason,
            "detail": str(exc)[:200], "payload_bytes": len(raw), "rejected_total": total, "version": zm.VERSION})
        if self.loss.zenoh_rejected.get(exc.reason, 0) <= REJECTED_EVENTS:
            self.event(t_ns, fx.WARNING, f"rejected {key}: {exc}", "recorder")

    def _zenoh_topic(self, kind: str, robot: str) -> str:
        """``/robot/<robot>/<kind>`` for beacons and telemetry, registered once and cached."""
        topic = f"/robot/{robot}/{kind}"
        self._channel(topic, schemas.beacon if kind == "beacon" else schemas.telemetry)
        self._topics[(kind, robot)] = topic
        return topic

    def _seq(self, t_ns: int, key: str, seq: int) -> None:
        with self._zen_lock:
            tr = self.loss.zenoh.get(key)
            if tr is None:
                tr = self.loss.zenoh[key] = SeqTrack()
            missing = tr.see(int(seq))
        if missing:
            self.event(t_ns, fx.WARNING, f"{key}: {missing} message(s) missing before seq {seq}", "recorder")

    def _mode_events(self, t_ns: int, robot: str, mode: str, missing: tuple[str, ...] | None) -> None:
        before = self._mode.get(robot)
        if before != mode:
            self._mode[robot] = mode
            level = fx.ERROR if mode == "fault" else fx.WARNING if mode in ("degraded", "stopping") else fx.INFO
            self.event(t_ns, level, f"{robot}: mode {before or '-'} -> {mode}", f"robot/{robot}")
        if missing is not None and self._missing.get(robot, ()) != missing:
            old = self._missing.get(robot, ())
            self._missing[robot] = missing
            if missing:
                self.event(t_ns, fx.WARNING, f"{robot}: degraded, stale neighbours {', '.join(missing)}",
                           f"robot/{robot}")
            elif old:
                self.event(t_ns, fx.INFO, f"{robot}: all neighbours fresh again", f"robot/{robot}")

    # -- plant ----------------------------------------------------------------------
    def on_plant_state(self, robot: str, state: Mapping[str, Any], t_ns: int | None = None) -> None:
        """Log one car's ground truth (``dualbeacon.PlantState`` fields) on ``/plant/<robot>/state``."""
        t = t_ns if t_ns is not None else self.clock_ns()
        topic = f"/plant/{robot}/state"
        self._channel(topic, schemas.plant_state)
        self.log.write(topic, t, state)
        self.view.plant[robot] = dict(state)

    # -- viz --------------------------------------------------------------------------
    def tick(self, t_ns: int | None = None) -> None:
        """Write ``/viz/scene``, ``/tf`` and ``/formation/gaps`` for the current fleet state."""
        t = t_ns if t_ns is not None else self.clock_ns()
        cars = self.view.cars()
        if not cars:
            return
        self._channel("/viz/scene", schemas.scene_update)
        self._channel("/tf", schemas.frame_transforms)
        self.log.write("/viz/scene", t, fx.scene_update(t, cars))
        self.log.write("/tf", t, fx.frame_transforms(t, cars))
        if len(cars) > 1:
            ids = [c["id"] for c in cars]
            self._channel("/formation/gaps", lambda: schemas.formation_gaps(ids))
            self.log.write("/formation/gaps", t, schemas.formation_gaps_message(
                t / 1e9, ids, {c["id"]: c["x_m"] for c in cars}, self.view.offsets_m))

    # -- end ---------------------------------------------------------------------------
    def finish(self) -> dict[str, Any]:
        """Write the ``loss_summary`` metadata record and return the summary (the log stays open)."""
        s = self.loss.summary(self.log.dropped, self.robots)
        s["lost_total"] = lost_total(s)
        self.log.metadata("loss_summary", {k: (v if isinstance(v, str) else json.dumps(v)) for k, v in s.items()})
        return s
