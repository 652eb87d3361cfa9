"""``dualbeacon record``: tap the CAN bus and Zenoh, write one MCAP file, lose nothing.

Structure
---------
- :class:`Recorder` turns what was received into MCAP messages and keeps the
  "nothing lost" accounting (:class:`LossAccounting`). It writes through one
  :class:`tools.mcaplog.AsyncMcapLog`, whose queue is the single point where
  both taps meet; the disk work is on the log's writer thread.
- :class:`CanTap` (a thread) receives every frame from a HAL bus
  (:func:`hal.bus.open_bus`) and hands it to :meth:`Recorder.on_can_frame`.
- :class:`ZenohTap` subscribes to ``dualbeacon/<fleet>/**``
  (:func:`comms.messages.fleet_wildcard`) and hands each sample to
  :meth:`Recorder.on_zenoh`, on a thread of its own.
- Both taps work in batches: they take everything queued (socket buffer,
  Zenoh FIFO), then sleep (CAN 20 ms, Zenoh 5 ms). A thread wake-up per frame
  cost more CPU than the frame itself. A CAN frame's log time is its interface
  receive time all the same; a Zenoh sample's is when the tap took it, up to
  5 ms after it arrived (``--can-poll-ms`` / ``--zenoh-poll-ms`` 0: one wake-up
  per message).
- :class:`VizTimer` (a thread) calls :meth:`Recorder.tick` at ~20 Hz: the 3D
  scene (``/viz/scene``, ``/tf``) and ``/formation/gaps``.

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
``/plant/<id>/state``                   plant ground truth (:meth:`Recorder.on_plant_state`)
``/viz/scene``, ``/tf``                 fleet 3D view at ~20 Hz
``/formation/gaps``                     ``gap_<A>_<B>_m`` between consecutive cars
``/events``                             mode changes, faults, degraded neighbours, gaps
======================================  ================================================

Loss accounting: every safety frame's 4-bit rolling counter is checked per
arbitration id (a jump of d > 1 counts d - 1 lost frames of that node), every
beacon / telemetry / reference sequence number per sender, and the log's own
queue drops. The totals go into the MCAP metadata record ``loss_summary`` and
are printed at exit.

Robot ids: CAN node ids map to robot ids through the scenario's robots
(``node_id``); an unknown node is named ``node<N>``.
"""
from __future__ import annotations

import argparse
import json
import os
import signal
import sys
import threading
import time
from collections import deque
from dataclasses import dataclass, field
from typing import Any, Callable, Mapping

from comms import messages as zm
from hal import codec
from hal.frames import Frame
from tools import foxglove as fx
from tools import schemas
from base.errors import BeaconRejected, DualbeaconError, EnvironmentUnavailable, FrameRejected, ProtocolError
from tools.mcaplog import AsyncMcapLog

KIND_BY_MESSAGE = schemas.KIND_BY_MESSAGE
#: The recorder's liveliness token name, ``dualbeacon/<fleet>/alive/recorder``.
RECORDER_TOKEN = "recorder"
HEARTBEAT_NODE = schemas.HEARTBEAT_NODE
VIZ_HZ = 20.0
_MODE_NAMES = {m: m.name.lower() for m in zm.SafetyMode}  # as written in beacon and telemetry messages
_MAX_CACHED_KEYS = 4096  # Zenoh keys whose parse is cached (a flood of distinct keys is not cached)
#: CanTap's default receive batching: sleep this long when the socket is empty, s (20 ms: 2.5 points of
#: a core less than 5 ms at the 3-car SITL load, and a frame's log time is its kernel timestamp anyway).
CAN_POLL_S = 0.02
#: :meth:`CanTap.stop` logs the tap's backlog for at most this long [s] (an interface without receive
#: timestamps could otherwise keep it draining while its senders run).
DRAIN_LIMIT_S = 1.0
#: ZenohTap's default: sleep this long when its FIFO is empty, s; and the FIFO's size, samples
#: (~45 s of the 3-car SITL's ~1400 samples/s).
ZENOH_POLL_S = 0.005
ZENOH_FIFO = 1 << 16


# --------------------------------------------------------------------------- accounting
@dataclass
class _SeqTrack:
    received: int = 0
    gaps: int = 0          # missing sequence numbers
    repeats: int = 0       # same or older number again
    last: int | None = None

    def see(self, seq: int, modulo: int | None = None) -> int:
        """Record one sequence number; return how many were missing before it."""
        self.received += 1
        missing = 0
        if self.last is not None:
            d = (seq - self.last) % modulo if modulo else seq - self.last
            if d == 0 or (modulo is None and d < 0):
                self.repeats += 1
                return 0
            missing = d - 1
            self.gaps += missing
        self.last = seq
        return missing


def _publish_ns(timestamp_s: float) -> int:
    """A sender's timestamp as an MCAP publish time: clamped to [0, 2^63) (a sender's clock is not trusted)."""
    if not (timestamp_s == timestamp_s) or timestamp_s <= 0.0:  # NaN or negative
        return 0
    return min(int(timestamp_s * 1e9), (1 << 63) - 1)


@dataclass
class LossAccounting:
    """Counts what the recorder received against the senders' own counters.

    Attributes
    ----------
    can_frames : dict[int, int]
        Frames received per CAN node id (0 = not a protocol id).
    can_counters : dict[int, _SeqTrack]
        Rolling-counter tracking per arbitration id (safety frames only).
    decode_errors : dict[str, int]
        Decode failures by reason.
    zenoh : dict[str, _SeqTrack]
        Sequence tracking per ``<kind>/<robot>`` (beacon, telemetry, reference).
    zenoh_rejected : dict[str, int]
        Zenoh payloads that failed decoding, by reason.
    can_malformed : int
        Datagrams on the CAN channel that were no frame (udp_multicast), dropped by the bus.
    """

    can_frames: dict[int, int] = field(default_factory=dict)
    can_counters: dict[int, _SeqTrack] = field(default_factory=dict)
    decode_errors: dict[str, int] = field(default_factory=dict)
    error_frames: int = 0
    can_malformed: int = 0
    zenoh: dict[str, _SeqTrack] = field(default_factory=dict)
    zenoh_rejected: dict[str, int] = field(default_factory=dict)
    zenoh_unknown_keys: int = 0

    def summary(self, log_dropped: int = 0, names: Mapping[int, str] | None = None) -> dict[str, Any]:
        """A JSON-able summary; ``*_gaps_total`` are the "nothing lost" figures (should be 0)."""
        names = names or {}
        per_node: dict[str, dict[str, int]] = {}
        for node, n in sorted(self.can_frames.items()):
            per_node[names.get(node, f"node{node}")] = {"frames": n, "counter_gaps": 0, "counter_repeats": 0}
        for arb, tr in self.can_counters.items():
            node = arb >> codec.NODE_SHIFT
            d = per_node.setdefault(names.get(node, f"node{node}"), {"frames": 0, "counter_gaps": 0,
                                                                      "counter_repeats": 0})
            d["counter_gaps"] += tr.gaps
            d["counter_repeats"] += tr.repeats
        zen = {k: {"received": t.received, "gaps": t.gaps, "repeats": t.repeats} for k, t in sorted(self.zenoh.items())}
        return {
            "can_frames_total": sum(self.can_frames.values()),
            "can_counter_gaps_total": sum(t.gaps for t in self.can_counters.values()),
            "can_counter_repeats_total": sum(t.repeats for t in self.can_counters.values()),
            "can_decode_errors_total": sum(self.decode_errors.values()),
            "can_error_frames": self.error_frames,
            "can_malformed_total": self.can_malformed,
            "beacon_gaps_total": sum(t.gaps for k, t in self.zenoh.items() if k.startswith("beacon/")),
            "telemetry_gaps_total": sum(t.gaps for k, t in self.zenoh.items() if k.startswith("telemetry/")),
            "reference_gaps_total": sum(t.gaps for k, t in self.zenoh.items() if k.startswith("reference")),
            "plant_gaps_total": sum(t.gaps for k, t in self.zenoh.items() if k == "plant"),
            "zenoh_received_total": sum(t.received for t in self.zenoh.values()),
            "zenoh_rejected_total": sum(self.zenoh_rejected.values()),
            "zenoh_unknown_keys": self.zenoh_unknown_keys,
            "mcap_dropped": int(log_dropped),
            "can_per_node": per_node,
            "can_decode_errors": dict(self.decode_errors),
            "zenoh_per_sender": zen,
            "zenoh_rejected": dict(self.zenoh_rejected),
        }


def lost_total(summary: Mapping[str, Any]) -> int:
    """Everything counted as lost in a :meth:`LossAccounting.summary` (0 = nothing lost)."""
    return int(summary["can_counter_gaps_total"] + summary["beacon_gaps_total"] + summary["telemetry_gaps_total"]
               + summary["reference_gaps_total"] + summary["plant_gaps_total"] + summary["mcap_dropped"])


# --------------------------------------------------------------------------- recorder
class Recorder:
    """Turns received frames and samples into MCAP messages (thread safe per source).

    Parameters
    ----------
    log : AsyncMcapLog
        Where to write (the recorder does not close it; :meth:`finish` writes
        the loss summary).
    robots : mapping of int to str, optional
        CAN node id -> robot id.
    offsets_m : mapping of str to float, optional
        Robot id -> formation offset, m (for ``error_<A>_<B>_m`` in ``/formation/gaps``).
    order : list of str, optional
        Robot order for the gaps (default: as first seen).
    clock_ns : callable, optional
        Log-time source, ns (default ``time.time_ns``).
    """

    def __init__(self, log: AsyncMcapLog, robots: Mapping[int, str] | None = None,
                 offsets_m: Mapping[str, float] | None = None, order: list[str] | None = None,
                 clock_ns: Callable[[], int] = time.time_ns) -> None:
        self.log = log
        self.robots = dict(robots or {})
        self.offsets_m = dict(offsets_m or {})
        self.order = list(order or [])
        self.clock_ns = clock_ns
        self.loss = LossAccounting()
        self.guard: Any = None  # security hook (issue 22): a comms.auth.Guard verifying beacons and references
        # CAN accounting is updated without a lock: feed on_can_frame from one thread (one CanTap).
        self._zen_lock = threading.Lock()
        self._plant: dict[str, dict[str, Any]] = {}
        self._beacon: dict[str, dict[str, Any]] = {}
        self._telemetry: dict[str, dict[str, Any]] = {}
        self._mode: dict[str, str] = {}
        self._missing: dict[str, tuple[str, ...]] = {}
        self._driver_state: dict[tuple[str, str], tuple] = {}
        self._registered: set[str] = set()
        self._raw_topics: dict[str, str] = {}  # channel -> /can/<channel>
        self._key_kinds: dict[str, str] = {}  # Zenoh key -> its kind (comms.messages.parse_key)
        self._topics: dict[tuple[str, str], str] = {}  # (beacon | telemetry, robot) -> topic
        self._routes: dict[int, tuple] = {}  # arbitration id -> Recorder._route(...)
        self._decoded_schema: dict[str, tuple[str, dict]] = {}
        for m in codec.DB.messages:
            kind = KIND_BY_MESSAGE.get(m.name, m.name)
            if kind not in self._decoded_schema:
                self._decoded_schema[kind] = (schemas.heartbeat(m) if kind == "heartbeat"
                                              else schemas.decoded_frame(m))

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
                tr = self.loss.can_counters[arb] = _SeqTrack()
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
        try:
            if self.guard is not None and kind in ("beacon", "reference"):  # security hook (issue 22)
                payload = self.guard.open(key, payload)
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
                self.log.write(topic, t_ns, d, _publish_ns(t.timestamp_s))
                self._telemetry[rid] = d
                self._mode_events(t_ns, rid, mode, tuple(missing))
            elif kind == "beacon":
                b = zm.decode_beacon(payload, key)
                rid = b.robot_id
                mode = _MODE_NAMES.get(b.mode) or b.mode.name.lower()
                d = {"timestamp_s": b.timestamp_s, "sender": rid, "seq": b.seq, "x_m": b.x_m,
                     "v_m_s": b.v_m_s, "obs_x_m": b.obs_x_m, "obs_v_m_s": b.obs_v_m_s,
                     "mode": mode, "version": zm.VERSION}
                self._seq(t_ns, f"beacon/{rid}", b.seq)
                topic = self._topics.get(("beacon", rid)) or self._zenoh_topic("beacon", rid)
                self.log.write(topic, t_ns, d, _publish_ns(b.timestamp_s))
                self._beacon[rid] = d
                self._mode_events(t_ns, rid, mode, None)
            elif kind == "reference":
                r = zm.decode_reference(payload, key)
                self._seq(t_ns, "reference", r.seq)
                self._channel("/reference", schemas.reference)
                self.log.write("/reference", t_ns, {"timestamp_s": r.timestamp_s, "seq": r.seq, "x_m": r.x_m,
                                                    "v_m_s": r.v_m_s, "a_m_s2": r.a_m_s2, "version": zm.VERSION},
                               _publish_ns(r.timestamp_s))
            elif kind == "plant":  # the SITL plant's ground truth of every car, a few steps a message
                batch = zm.decode_plant_truth_batch(payload)
                for pt, sampled_s in zip(batch.steps, batch.sampled_s):
                    self._seq(t_ns, "plant", pt.seq)
                    # logged when the plant sampled it (a step waits for its batch), never after its arrival
                    step_ns = min(int(sampled_s * 1e9), t_ns)
                    for car in pt.cars:
                        self.on_plant_state(car.robot_id, {"timestamp_s": pt.timestamp_s, **car.fields()}, step_ns)
            else:  # alive tokens are liveliness, not data
                return
        except BeaconRejected as exc:
            with self._zen_lock:
                self.loss.zenoh_rejected[exc.reason] = self.loss.zenoh_rejected.get(exc.reason, 0) + 1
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
                tr = self.loss.zenoh[key] = _SeqTrack()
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
        self._plant[robot] = dict(state)

    # -- viz --------------------------------------------------------------------------
    def cars(self) -> list[dict[str, Any]]:
        """The fleet as the 3D view draws it: plant truth when known, else beacons + telemetry."""
        ids = list(self.order)
        for src in (self._plant, self._beacon):
            ids += [r for r in src if r not in ids]
        out = []
        for r in ids:
            p, b, t = self._plant.get(r), self._beacon.get(r), self._telemetry.get(r, {})
            if p is not None:
                x, pitch, yaw, fallen = p.get("x_m"), p.get("pitch_rad"), p.get("yaw_rad", 0.0), p.get("fallen")
            elif b is not None:
                x, pitch, yaw, fallen = b.get("x_m"), t.get("est_pitch_rad", t.get("pitch_rad", 0.0)), 0.0, False
            else:
                continue
            out.append({"id": r, "x_m": x, "pitch_rad": pitch, "yaw_rad": yaw, "fallen": bool(fallen),
                        "slot_x_m": t.get("desired_x_m")})
        return out

    def tick(self, t_ns: int | None = None) -> None:
        """Write ``/viz/scene``, ``/tf`` and ``/formation/gaps`` for the current fleet state."""
        t = t_ns if t_ns is not None else self.clock_ns()
        cars = self.cars()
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
                t / 1e9, ids, {c["id"]: c["x_m"] for c in cars}, self.offsets_m))

    # -- end ---------------------------------------------------------------------------
    def finish(self) -> dict[str, Any]:
        """Write the ``loss_summary`` metadata record and return the summary (the log stays open)."""
        s = self.loss.summary(self.log.dropped, self.robots)
        s["lost_total"] = lost_total(s)
        self.log.metadata("loss_summary", {k: (v if isinstance(v, str) else json.dumps(v)) for k, v in s.items()})
        return s


class TeeLog:
    """Write to an :class:`AsyncMcapLog` and publish the same bytes on a :class:`tools.foxglove.LiveView`.

    Has the parts of the log API the recorder uses (``add_channel``, ``write``,
    ``metadata``, ``attachment``, ``dropped``, ``close``).
    """

    def __init__(self, log: AsyncMcapLog, live: Any) -> None:
        self.log, self.live = log, live
        self.path = log.path

    @property
    def dropped(self) -> int:
        return self.log.dropped

    @property
    def message_count(self) -> int:
        return self.log.message_count

    def add_channel(self, topic: str, schema_name: str, json_schema: Any, metadata: Any = None) -> int:
        self.live.add_channel(topic, schema_name, json_schema)
        return self.log.add_channel(topic, schema_name, json_schema, metadata)

    def write(self, topic: str, log_time_ns: int, message: Mapping[str, Any], publish_time_ns: int | None = None) -> bool:
        from tools.mcaplog import encode_json

        data = encode_json(message)
        if topic not in self.live._channels:
            self.live.add_channel(topic, *schemas.schema_for_topic(topic))
        self.live.publish(topic, log_time_ns, data)
        return self.log.write_encoded(topic, log_time_ns, data, publish_time_ns)

    def metadata(self, name: str, data: Mapping[str, Any]) -> None:
        self.log.metadata(name, data)

    def attachment(self, *a: Any, **kw: Any) -> None:
        self.log.attachment(*a, **kw)

    def close(self) -> None:
        try:
            self.live.close()
        finally:
            self.log.close()


# --------------------------------------------------------------------------- taps
class CanTap(threading.Thread):
    """Receive every frame of a HAL bus and feed the recorder (its own thread).

    Parameters
    ----------
    bus : hal.bus.CanBus
        An open bus (the tap closes it when it stops).
    recorder : Recorder
        Where frames go.
    poll_s : float, optional
        Batch the receive (default :data:`CAN_POLL_S`, 20 ms): take every frame
        the socket holds, then sleep ``poll_s``. The socket buffer (16 MB) keeps
        what arrives meanwhile, so nothing is lost, and the thread wakes ~50 times
        a second instead of once per frame (a 3-car SITL sends ~2500 frames/s;
        each wake-up cost more CPU than the frame). Batching does not move a
        frame in time: its log time and ``timestamp_s`` are both the
        interface's receive time (SO_TIMESTAMP on socketcan and udp_multicast).
        0 waits for each frame.

    :meth:`stop` drains: every frame received before it is logged, so a tap
    that fell behind (its process starved of CPU) loses none of its backlog.
    """

    def __init__(self, bus: Any, recorder: Recorder, poll_s: float = CAN_POLL_S) -> None:
        super().__init__(name=f"can-tap:{getattr(bus, 'channel', '?')}", daemon=True)
        self.bus = bus
        self.recorder = recorder
        self.poll_s = float(poll_s)
        self.frames = 0
        self.error: BaseException | None = None
        self._stop_at: float | None = None   # epoch s of stop(); frames received before it are drained

    def run(self) -> None:
        rec, recv, poll_s = self.recorder, self.bus.recv, self.poll_s
        timeout_s = 0.0 if poll_s > 0 else 0.05
        try:
            while True:
                stop_at = self._stop_at  # read before the receive: what was queued before stop() is logged
                f = recv(timeout_s)
                if f is None:
                    if stop_at is not None:
                        return
                    if poll_s > 0:
                        time.sleep(poll_s)  # the socket is empty: let frames gather
                    continue
                if stop_at is not None and (f.timestamp_s > stop_at or time.time() > stop_at + DRAIN_LIMIT_S):
                    return  # received after stop() (the senders may still be running): the drain is done
                if f.channel is None:
                    f.channel = self.bus.channel
                rec.on_can_frame(f)  # log time: the interface's receive time (kernel timestamp), not now
                self.frames += 1
        except DualbeaconError as exc:  # BusOffError / BusError: note it, stop tapping
            self.error = exc
            rec.event(time.time_ns(), fx.ERROR, f"CAN tap stopped: {exc}", "recorder")
        except BaseException as exc:  # pragma: no cover - a bug; keep the log going
            self.error = exc

    def stop(self, timeout_s: float = 2.0) -> None:
        """Log every frame the interface received before this call (a recorder that fell behind has a
        backlog in its socket), then stop; wait at most ``timeout_s`` [s]."""
        self._stop_at = time.time()
        if self.is_alive():
            self.join(timeout_s)
        self.recorder.loss.can_malformed = self.bus.health().rx_malformed
        try:
            self.bus.close()
        except Exception:
            pass


class ZenohTap:
    """Subscribe to ``dualbeacon/<fleet>/**`` and feed the recorder.

    Parameters
    ----------
    session : zenoh.Session
        An open session (from :func:`comms.session.open_session`); closed by :meth:`stop`.
    fleet : str
        Fleet name.
    recorder : Recorder
        Where samples go.
    poll_s : float, optional
        Batch the samples (default :data:`ZENOH_POLL_S`, 5 ms): Zenoh's
        callback only stamps each sample with its receive time and queues it,
        and a thread of the tap's own takes all it holds, then sleeps
        ``poll_s``; as for :class:`CanTap`, that is ~200 wake-ups a second
        instead of one per sample. The log time is the receive time either
        way. 0 handles each sample in Zenoh's callback instead.
    capacity : int, optional
        Queue size, samples (default :data:`ZENOH_FIFO`). When it is full,
        Zenoh's callback waits for the tap to drain it (so Zenoh holds back
        the session's receive), and nothing is dropped here.
    """

    def __init__(self, session: Any, fleet: str, recorder: Recorder, poll_s: float = ZENOH_POLL_S,
                 capacity: int = ZENOH_FIFO) -> None:
        from comms.messages import alive_key, fleet_wildcard

        self.session = session
        self.recorder = recorder
        self.poll_s = float(poll_s)
        self.capacity = int(capacity)
        self.samples = 0
        self.key = fleet_wildcard(fleet)
        self._stopping = False
        self._thread: threading.Thread | None = None
        self._queue: deque[tuple[int, Any]] = deque()
        if self.poll_s > 0:
            self._sub = session.declare_subscriber(self.key, self._stamp)
            self._thread = threading.Thread(target=self._poll, name="zenoh-tap", daemon=True)
            self._thread.start()
        else:
            self._sub = session.declare_subscriber(self.key, self._on_sample)
        # Declared after the subscriber: a peer that sees this token already knows the subscription
        # (the SITL's firmware and plant wait for it, so nothing is published before the recorder listens).
        self._token = session.liveliness().declare_token(alive_key(fleet, RECORDER_TOKEN))

    def _on_sample(self, sample: Any, recv_ns: int | None = None) -> None:
        self.samples += 1
        t_ns = time.time_ns() if recv_ns is None else recv_ns
        try:
            self.recorder.on_zenoh(str(sample.key_expr), sample.payload.to_bytes(), t_ns)
        except Exception as exc:  # never kill Zenoh's thread (or the tap's)
            self.recorder.event(time.time_ns(), fx.ERROR, f"recorder failed on {sample.key_expr}: {exc}", "recorder")

    def _stamp(self, sample: Any) -> None:
        """Zenoh's callback: the receive time and the sample, queued for the tap's thread."""
        q = self._queue
        while len(q) >= self.capacity and not self._stopping:
            time.sleep(0.001)           # hold Zenoh's receive back until the tap catches up
        q.append((time.time_ns(), sample))

    def _poll(self) -> None:
        q, on_sample, poll_s = self._queue, self._on_sample, self.poll_s
        while True:
            stopping = self._stopping  # read before draining: what was queued before stop() is logged
            if q:
                t_ns, sample = q.popleft()
                on_sample(sample, t_ns)
            elif stopping:
                return
            else:
                time.sleep(poll_s)

    def stop(self, timeout_s: float = 2.0) -> None:
        self._stopping = True
        if self._thread is not None and self._thread.is_alive():
            self._thread.join(timeout_s)
        for ent in (self._token, self._sub):
            try:
                ent.undeclare()
            except Exception:
                pass
        try:
            self.session.close()
        except Exception:
            pass


class VizTimer(threading.Thread):
    """Call :meth:`Recorder.tick` at ``hz`` on its own thread."""

    def __init__(self, recorder: Recorder, hz: float = VIZ_HZ) -> None:
        super().__init__(name="viz-timer", daemon=True)
        self.recorder, self.period_s = recorder, 1.0 / hz
        self._stopping = False

    def run(self) -> None:
        nxt = time.monotonic()
        while not self._stopping:
            nxt += self.period_s
            time.sleep(max(0.0, nxt - time.monotonic()))
            self.recorder.tick()

    def stop(self) -> None:
        self._stopping = True
        if self.is_alive():
            self.join(1.0)


# --------------------------------------------------------------------------- CLI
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
    from comms import security  # issue 22: --keys DIR | --insecure

    security.add_arguments(parser)
    parser.add_argument("--zenoh-poll-ms", type=float, default=ZENOH_POLL_S * 1e3, metavar="MS",
                        help="batch Zenoh samples the same way (default %(default)g; their log times come up to MS "
                             "after the receive); 0 handles each in Zenoh's callback")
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


def main(args: argparse.Namespace) -> int:
    robots: dict[int, str] = {}
    offsets: dict[str, float] = {}
    order: list[str] = []
    fleet = args.fleet or "fleet0"
    can_block: dict[str, Any] = {}
    zenoh_block: dict[str, Any] = {}
    scen = None
    if args.scenario:
        from tools.scenario import load_scenario

        scen = load_scenario(args.scenario).with_overrides(args.run_duration, args.run_seed)
        robots = {r.node_id: r.id for r in scen.robots}
        offsets = {r.id: r.offset_m for r in scen.robots}
        order = [r.id for r in scen.robots]
        fleet = args.fleet or scen.fleet
        can_block, zenoh_block = dict(scen.can), dict(scen.zenoh)

    stop = {"sig": None}

    def on_signal(signum: int, _frame: Any) -> None:
        stop["sig"] = signum

    old = {s: signal.signal(s, on_signal) for s in (signal.SIGINT, signal.SIGTERM)}
    if args.nice:
        os.nice(args.nice)
    if args.rt_priority or args.batch:
        from base.realtime import set_realtime_priority

        print(f"dualbeacon record: {set_realtime_priority(args.rt_priority, batch=args.batch)}", flush=True)
    log: Any = AsyncMcapLog(args.out)
    if args.foxglove_ws is not None:
        from tools.foxglove import LiveView

        try:
            live = LiveView(port=args.foxglove_ws)
        except ImportError as exc:
            log.close()
            raise EnvironmentUnavailable(f"--foxglove-ws needs foxglove-sdk (pip install -e '.[live]'): {exc}") from exc
        print(f"dualbeacon record: live view on ws://127.0.0.1:{live.port}", flush=True)
        log = TeeLog(log, live)
    rec = Recorder(log, robots, offsets, order)
    log.metadata("recording", {"scenario": args.scenario or "", "fleet": fleet, "robots": json.dumps(robots),
                               "started_ns": str(time.time_ns()), "tool": "dualbeacon record",
                               "mode": args.run_mode or "unknown"})
    if scen is not None:
        from tools.runlog import scenario_metadata

        log.metadata("scenario", scenario_metadata(scen))  # lets `dualbeacon report` read the log alone
    if scen is not None and scen.source and scen.source != "<memory>":
        try:
            with open(scen.source, "rb") as f:
                log.attachment("scenario.yaml", f.read(), "text/yaml")
        except OSError:
            pass
    can_tap = zen_tap = None
    viz = VizTimer(rec)
    try:
        if not args.no_can:
            from hal.bus import CanConfig, open_bus

            if args.bus:
                iface, _, chan = args.bus.partition(":")
                cfg = CanConfig(interface=iface, channel=chan or None)
            else:
                cfg = CanConfig.from_mapping(can_block or None, args.scenario or "<record>")
            can_tap = CanTap(open_bus(cfg), rec, poll_s=max(0.0, args.can_poll_ms) / 1e3)
            can_tap.start()
        if not args.no_zenoh:
            from comms.session import ZenohConfig, open_session

            zcfg = ZenohConfig.from_dict(zenoh_block, connect=args.zenoh_connect, listen=args.zenoh_listen)
            # --- security hook (issue 22): TLS + ACL; verify what is logged, count what is rejected
            from base.errors import ConfigError
            from comms import security

            keys_dir = getattr(args, "keys", None)
            if keys_dir and scen is None:
                raise ConfigError("command line", "--keys", "a --scenario too (the ACL comes from its graph)")
            sec = None if scen is None else security.for_member(
                keys_dir, "recorder", fleet, scen.topology.hears(scen.robot_ids), scen.topology.reference_to,
                [f"car-{r}" for r in scen.robot_ids] + ["remote"], signs=False, who="dualbeacon record")
            if sec is not None:
                zcfg, rec.guard = sec.apply(zcfg), sec.guard
            log.metadata("security", {"secured": str(sec is not None).lower(), "keys": keys_dir or ""})
            # --- end security hook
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
        log.close()
        for s, h in old.items():
            signal.signal(s, h)
    print_loss_summary(summary, args.out)
    return 0


def print_loss_summary(s: Mapping[str, Any], path: str = "", out: Any = None) -> None:
    """Print the loss accounting in a few lines."""
    out = out or sys.stdout
    p = lambda *a: print(*a, file=out)  # noqa: E731
    verdict = "nothing lost" if s.get("lost_total", lost_total(s)) == 0 else "LOSSES"
    p(f"dualbeacon record: {path}: {verdict}")
    p(f"  CAN: {s['can_frames_total']} frames, counter gaps {s['can_counter_gaps_total']}, repeats "
      f"{s['can_counter_repeats_total']}, decode errors {s['can_decode_errors_total']}, error frames {s['can_error_frames']}, "
      f"malformed datagrams {s['can_malformed_total']}")
    for node, d in s["can_per_node"].items():
        p(f"    {node}: {d['frames']} frames, gaps {d['counter_gaps']}, repeats {d['counter_repeats']}")
    p(f"  Zenoh: {s['zenoh_received_total']} samples, beacon gaps {s['beacon_gaps_total']}, telemetry gaps "
      f"{s['telemetry_gaps_total']}, reference gaps {s['reference_gaps_total']}, plant truth gaps "
      f"{s['plant_gaps_total']}, rejected {s['zenoh_rejected_total']}")
    p(f"  MCAP queue drops: {s['mcap_dropped']}")
