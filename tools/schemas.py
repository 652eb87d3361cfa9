"""JSON Schemas of every MCAP channel the project writes: the one source of truth.

Each function returns ``(schema_name, schema)``. ``schema`` is a ``dict`` for
the project's own ``dualbeacon.*`` schemas and the verbatim ``bytes`` of
Foxglove's published JSON Schema for the ``foxglove.*`` ones (vendored from
npm ``@foxglove/schemas`` in ``tools/foxglove_schemas/``; see its README).
Both forms are accepted by :meth:`tools.mcaplog.McapLog.add_channel`.

Channels
--------
=============================  ==========================  =============================================
topic                          schema name                 what
=============================  ==========================  =============================================
``/plant/<id>/state``          ``dualbeacon.PlantState``   ground truth, published by the plant
``/robot/<id>/telemetry``      ``dualbeacon.Telemetry``    firmware telemetry (extra fields allowed)
``/robot/<id>/beacon``         ``dualbeacon.Beacon``       the car's Zenoh beacon (extra fields allowed)
``/robot/<id>/<kind>``         ``dualbeacon.can.<Msg>``    a CAN frame decoded through ``hal/protocol.dbc``
                               or ``dualbeacon.DecodedFrame``   (generic, when the DBC message is unknown);
                               ``/robot/<id>/heartbeat`` is ``dualbeacon.can.Heartbeat`` (field ``node``)
``/can/<channel>``             ``dualbeacon.CanFrame``     every raw frame on that bus
``/can/decode_errors``         ``dualbeacon.DecodeError``  frames that failed DBC/E2E decoding
``/reference``                 ``dualbeacon.Reference``    the remote's reference (extra fields allowed)
``/formation/gaps``            ``dualbeacon.FormationGaps``  ``gap_<A>_<B>_m`` fields
``/events``                    ``foxglove.Log``            mode changes, faults, degraded neighbours
``/viz/scene``                 ``foxglove.SceneUpdate``    3D view of the fleet
``/tf``                        ``foxglove.FrameTransforms``  world -> car_<id>, world -> fleet
=============================  ==========================  =============================================

Every field has exactly one JSON type name, as Foxglove's JSON Schema reader
needs (``tests/test_foxglove_studio.py`` opens a log in Foxglove Studio to
check it). A float that is NaN is written as ``null`` all the same.

Raw CAN data is written twice: ``data_hex`` (readable: ``"0a1b..."``) and
``data`` (array of byte values 0..255, so Foxglove can plot ``.data[3]``).

Every ``dualbeacon.*`` message starts with ``timestamp_s`` (s, the sender's
clock where there is one, else the receive time) and may carry ``version``
(integer message-format version).
"""
from __future__ import annotations

import functools
import os
import pathlib
import re
from collections.abc import Mapping, Sequence
from typing import Any

from base.errors import LogError

Schema = dict[str, Any] | bytes

FOXGLOVE_SCHEMA_DIR = pathlib.Path(__file__).resolve().parent / "foxglove_schemas"
#: Where the DBC lives (written by the HAL); override with ``$DUALBEACON_DBC``.
DEFAULT_DBC = pathlib.Path(__file__).resolve().parent.parent / "hal" / "protocol.dbc"

_NUM = {"type": "number"}
_INT = {"type": "integer"}
_BOOL = {"type": "boolean"}
_STR = {"type": "string"}
#: A float field. A NaN is written as JSON null (JSON has no NaN), so a NaN value is outside the
#: schema's type on purpose: Foxglove's JSON Schema reader (parseJsonSchema) takes one type name per
#: field and rejects the whole channel on a type list such as ["number", "null"].
_NULLNUM = {"type": "number", "description": "null when NaN"}


def _num(desc: str) -> dict[str, Any]:
    return {"type": "number", "description": f"{desc} (null when NaN)"}


def _obj(title: str, description: str, props: dict[str, Any], required: list[str],
         additional: bool | dict[str, Any] = False) -> dict[str, Any]:
    props = {"timestamp_s": {"type": "number", "description": "time, s"}, **props,
             "version": {"type": "integer", "description": "message format version"}}
    return {
        "$schema": "https://json-schema.org/draft/2020-12/schema",
        "title": title,
        "description": description,
        "type": "object",
        "properties": props,
        "required": ["timestamp_s", *required],
        "additionalProperties": additional,
    }


# --------------------------------------------------------------------------- dualbeacon.*
def plant_state() -> tuple[str, dict[str, Any]]:
    """``dualbeacon.PlantState``: one car's ground truth from the plant."""
    return "dualbeacon.PlantState", _obj(
        "dualbeacon.PlantState", "Ground-truth state of one car, published by the plant.",
        {
            "x_m": _num("position along the track, m"),
            "v_m_s": _num("speed along the track, m/s"),
            "pitch_rad": _num("body pitch, rad (0 = upright, + = leaning forward)"),
            "pitch_rate_rad_s": _num("pitch rate, rad/s"),
            "yaw_rad": _num("heading, rad"),
            "yaw_rate_rad_s": _num("yaw rate, rad/s"),
            "torque_left_nm": _num("left wheel torque applied, N m"),
            "torque_right_nm": _num("right wheel torque applied, N m"),
            "fallen": {"type": "boolean", "description": "the car has fallen over"},
        },
        ["x_m", "v_m_s", "pitch_rad", "pitch_rate_rad_s", "yaw_rad", "yaw_rate_rad_s",
         "torque_left_nm", "torque_right_nm", "fallen"],
        additional=True,
    )


def telemetry() -> tuple[str, dict[str, Any]]:
    """``dualbeacon.Telemetry``: one firmware control step. Extra fields are allowed."""
    return "dualbeacon.Telemetry", _obj(
        "dualbeacon.Telemetry", "Firmware telemetry of one control step (the firmware may add fields).",
        {
            "mode": {"type": "string", "description": "firmware mode, e.g. idle, balance, formation, fault"},
            "obs_x_m": _num("observer position estimate, m"),
            "obs_v_m_s": _num("observer speed estimate, m/s"),
            "desired_x_m": _num("desired position, m"),
            "desired_v_m_s": _num("desired speed, m/s"),
            "desired_pitch_rad": _num("desired pitch, rad"),
            "desired_pitch_rate_rad_s": _num("desired pitch rate, rad/s"),
            "est_x_m": _num("estimated position, m"),
            "est_v_m_s": _num("estimated speed, m/s"),
            "est_pitch_rad": _num("estimated pitch, rad"),
            "torque_left_nm": _num("left wheel torque command, N m"),
            "torque_right_nm": _num("right wheel torque command, N m"),
            "saturated": {"type": "boolean", "description": "a torque command hit its limit"},
            "degraded": {"type": "boolean", "description": "running with missing neighbours"},
            "missing_neighbours": {"type": "array", "items": {"type": "string"},
                                   "description": "ids of neighbours whose beacons are stale"},
            "loop_period_s": _num("measured control period, s"),
            "compute_s": _num("compute time of the step, s"),
            "overruns": {"type": "integer", "description": "deadline overruns so far"},
            "sensor_age_s": _num("how much older than due the sensor set of the step was, s (real time: "
                                 "whole periods, from the IMU counters; 0 in lockstep)"),
        },
        ["mode"],
        additional=True,
    )


def beacon() -> tuple[str, dict[str, Any]]:
    """``dualbeacon.Beacon``: a car's beacon as decoded from Zenoh (fields from comms.messages)."""
    return "dualbeacon.Beacon", _obj(
        "dualbeacon.Beacon", "A car's Zenoh beacon (fields defined by comms/messages.py).",
        {
            "sender": {"type": "string", "description": "sender robot id"},
            "seq": {"type": "integer", "description": "sender's sequence number"},
            "x_m": _num("position, m"),
            "v_m_s": _num("speed, m/s"),
        },
        [],
        additional=True,
    )


def reference() -> tuple[str, dict[str, Any]]:
    """``dualbeacon.Reference``: the remote-control reference (fields from comms.messages)."""
    return "dualbeacon.Reference", _obj(
        "dualbeacon.Reference", "The formation reference from the remote (fields defined by comms/messages.py).",
        {"x_m": _num("reference position, m"), "v_m_s": _num("reference speed, m/s"),
         "seq": {"type": "integer", "description": "sequence number"}},
        [], additional=True,
    )


def can_frame() -> tuple[str, dict[str, Any]]:
    """``dualbeacon.CanFrame``: one raw CAN frame as received."""
    return "dualbeacon.CanFrame", _obj(
        "dualbeacon.CanFrame", "One raw CAN frame as received on the bus.",
        {
            "channel": {"type": "string", "description": "bus channel name"},
            "arbitration_id": {"type": "integer", "minimum": 0, "description": "CAN id"},
            "is_extended_id": _BOOL,
            "is_error_frame": _BOOL,
            "is_remote_frame": _BOOL,
            "is_fd": _BOOL,
            "dlc": {"type": "integer", "minimum": 0, "maximum": 64, "description": "data length, bytes"},
            "data_hex": {"type": "string", "pattern": "^([0-9a-f]{2})*$", "description": "payload, lower-case hex"},
            "data": {"type": "array", "items": {"type": "integer", "minimum": 0, "maximum": 255},
                     "description": "payload bytes"},
        },
        ["arbitration_id", "is_extended_id", "is_error_frame", "is_remote_frame", "dlc", "data_hex", "data"],
    )


def decode_error() -> tuple[str, dict[str, Any]]:
    """``dualbeacon.DecodeError``: a frame that failed decoding, with running totals."""
    return "dualbeacon.DecodeError", _obj(
        "dualbeacon.DecodeError", "A CAN frame the recorder could not decode (unknown id, bad length, CRC, counter).",
        {
            "channel": _STR,
            "arbitration_id": {"type": "integer", "minimum": 0},
            "data_hex": _STR,
            "reason": {"type": "string", "description": "short reason, e.g. unknown_id, crc, counter"},
            "detail": _STR,
            "errors_total": {"type": "integer", "description": "decode errors so far in this recording"},
        },
        ["arbitration_id", "reason", "errors_total"],
    )


def zenoh_rejected() -> tuple[str, dict[str, Any]]:
    """``dualbeacon.ZenohRejected``: a Zenoh message the recorder refused (bad tag, replay, ...), and why."""
    return "dualbeacon.ZenohRejected", _obj(
        "dualbeacon.ZenohRejected", "A beacon or reference the recorder rejected; timestamp_s is its receive time.",
        {
            "key": {"type": "string", "description": "the Zenoh key it arrived on"},
            "sender_claimed": {"type": "string",
                               "description": "the member id its trailer names (unchecked; empty when unsigned)"},
            "reason": {"type": "string", "description": "unsigned, bad_tag, unknown_sender, key_mismatch, replay, "
                                                        "future, or a decode reason of comms.messages"},
            "detail": _STR,
            "payload_bytes": {"type": "integer", "minimum": 0},
            "rejected_total": {"type": "integer", "description": "Zenoh messages rejected so far in this recording"},
        },
        ["key", "sender_claimed", "reason", "rejected_total"],
    )


def decoded_frame_generic() -> tuple[str, dict[str, Any]]:
    """``dualbeacon.DecodedFrame``: DBC-decoded signals when the message is not known in advance."""
    return "dualbeacon.DecodedFrame", _obj(
        "dualbeacon.DecodedFrame", "A CAN frame decoded through hal/protocol.dbc; one numeric field per signal.",
        {"arbitration_id": {"type": "integer", "minimum": 0},
         "message": {"type": "string", "description": "DBC message name"}},
        [], additional={"type": ["number", "integer", "string", "boolean", "null"]},
    )


def decoded_frame(db_message: Any) -> tuple[str, dict[str, Any]]:
    """Schema of one DBC message's decoded signals, from a :class:`cantools.database.Message`.

    Parameters
    ----------
    db_message : cantools.database.can.Message
        The DBC message.

    Returns
    -------
    (str, dict)
        ``dualbeacon.can.<MessageName>`` and a schema with one ``number`` per
        signal (described with its unit, scale, range and comment).
    """
    props: dict[str, Any] = {"arbitration_id": {"type": "integer", "minimum": 0},
                             "message": {"type": "string", "description": "DBC message name"}}
    for sig in db_message.signals:
        parts = []
        if sig.unit:
            parts.append(f"unit {sig.unit}")
        parts.append(f"scale {sig.scale}, offset {sig.offset}")
        if sig.minimum is not None or sig.maximum is not None:
            parts.append(f"range [{sig.minimum}, {sig.maximum}]")
        if sig.comment:
            parts.append(str(sig.comment))
        props[sig.name] = {"type": "number", "description": "; ".join(parts)}
    name = f"dualbeacon.can.{db_message.name}"
    return name, _obj(name, f"CAN message {db_message.name} (0x{db_message.frame_id:x}) decoded through the DBC.",
                      props, [], additional={"type": ["number", "integer", "string", "boolean", "null"]})


#: DBC message name -> topic kind (``/robot/<id>/<kind>``); the heartbeats share one topic.
KIND_BY_MESSAGE = {
    "MotorCommand": "motor_cmd",
    "Imu": "imu",
    "Encoders": "encoders",
    "MotorStatus": "motor_status",
    "HeartbeatFirmware": "heartbeat",
    "HeartbeatDriver": "heartbeat",
    "HeartbeatImu": "heartbeat",
    "HeartbeatEncoders": "heartbeat",
}
#: Heartbeat message -> the ``node`` field of ``/robot/<id>/heartbeat``.
HEARTBEAT_NODE = {"HeartbeatFirmware": "firmware", "HeartbeatDriver": "driver", "HeartbeatImu": "imu",
                  "HeartbeatEncoders": "encoders"}


def heartbeat(db_message: Any) -> tuple[str, dict[str, Any]]:
    """``dualbeacon.can.Heartbeat``: any of the four heartbeats (same signals), with ``node``.

    Parameters
    ----------
    db_message : cantools.database.can.Message
        One of the ``Heartbeat*`` DBC messages (they share their signals).
    """
    _name, s = decoded_frame(db_message)
    s["title"] = "dualbeacon.can.Heartbeat"
    s["description"] = "Heartbeat of one node of a car; node is firmware, driver, imu or encoders."
    s["properties"]["node"] = {"type": "string", "enum": sorted(HEARTBEAT_NODE.values()),
                               "description": "which node sent it"}
    return "dualbeacon.can.Heartbeat", s


def decoded_kind(kind: str, dbc_path: str | None = None) -> tuple[str, dict[str, Any]]:
    """Schema of ``/robot/<id>/<kind>`` from the DBC (falls back to the generic one).

    Parameters
    ----------
    kind : str
        ``imu``, ``motor_cmd``, ``encoders``, ``motor_status`` or ``heartbeat``.
    dbc_path : str, optional
        See :func:`load_dbc`.
    """
    names = [n for n, k in KIND_BY_MESSAGE.items() if k == kind]
    if not names:
        return decoded_frame_generic()
    try:
        db = load_dbc(dbc_path)
        msg = db.get_message_by_name(names[0])
    except (LogError, KeyError):
        return decoded_frame_generic()
    return heartbeat(msg) if kind == "heartbeat" else decoded_frame(msg)


def formation_gaps(ids: Sequence[str] = ()) -> tuple[str, dict[str, Any]]:
    """``dualbeacon.FormationGaps``: ``gap_<A>_<B>_m`` = x_A - x_B for consecutive cars, m.

    Parameters
    ----------
    ids : sequence of str, optional
        Car ids in scenario order. Each consecutive pair gets its two fields named in
        ``properties`` (Foxglove lists and completes only those); any other pair still
        validates through ``patternProperties``.

    Returns
    -------
    (str, dict)
        The schema name and schema.
    """
    props = {}
    for a, b in zip(ids, ids[1:]):
        props[f"gap_{a}_{b}_m"] = _num(f"x_{a} - x_{b}, m")
        props[f"error_{a}_{b}_m"] = _num(f"gap_{a}_{b}_m minus its desired value (offset_{a} - offset_{b}), m")
    s = _obj("dualbeacon.FormationGaps",
             "Formation gaps: gap_<A>_<B>_m = x_A - x_B, m; error_<A>_<B>_m = gap - desired gap, m.",
             props, [], additional=False)
    s["patternProperties"] = {r"^(gap|error)_[A-Za-z0-9_]+_m$": _NULLNUM}  # ids may contain _
    return "dualbeacon.FormationGaps", s


def formation_gaps_message(t_s: float, ids: Sequence[str], x_m: Mapping[str, float | None],
                           offsets_m: Mapping[str, float]) -> dict[str, Any]:
    """A ``/formation/gaps`` message: consecutive cars in scenario order (the shipped layout's plots).

    Parameters
    ----------
    t_s : float
        Message time, s.
    ids : sequence of str
        Car ids in scenario order.
    x_m : mapping
        Position of each car, m (None or absent: its pairs are left out).
    offsets_m : mapping
        Formation offsets, m (a pair without both offsets has a gap but no error).

    Returns
    -------
    dict
        ``timestamp_s``, ``gap_<A>_<B>_m`` = x_A - x_B and ``error_<A>_<B>_m`` = gap - (offset_A - offset_B).
    """
    out: dict[str, Any] = {"timestamp_s": t_s}
    for a, b in zip(ids, ids[1:]):
        xa, xb = x_m.get(a), x_m.get(b)
        if xa is None or xb is None:
            continue
        g = float(xa) - float(xb)
        out[f"gap_{a}_{b}_m"] = g
        if a in offsets_m and b in offsets_m:
            out[f"error_{a}_{b}_m"] = g - (offsets_m[a] - offsets_m[b])
    return out


# --------------------------------------------------------------------------- foxglove.*
@functools.lru_cache(maxsize=None)
def foxglove_schema(name: str) -> bytes:
    """The verbatim text of Foxglove's JSON Schema ``name`` (e.g. ``foxglove.Log``).

    Raises
    ------
    LogError
        If it is not vendored in ``tools/foxglove_schemas/``.
    """
    path = FOXGLOVE_SCHEMA_DIR / f"{name}.json"
    try:
        return path.read_bytes()
    except OSError as exc:
        raise LogError(f"Foxglove schema {name} is not vendored ({path}): {exc.strerror}") from exc


def log() -> tuple[str, bytes]:
    """``foxglove.Log`` (``/events``)."""
    return "foxglove.Log", foxglove_schema("foxglove.Log")


def scene_update() -> tuple[str, bytes]:
    """``foxglove.SceneUpdate`` (``/viz/scene``)."""
    return "foxglove.SceneUpdate", foxglove_schema("foxglove.SceneUpdate")


def frame_transforms() -> tuple[str, bytes]:
    """``foxglove.FrameTransforms`` (``/tf``)."""
    return "foxglove.FrameTransforms", foxglove_schema("foxglove.FrameTransforms")


# --------------------------------------------------------------------------- DBC
@functools.lru_cache(maxsize=4)
def load_dbc(path: str | None = None) -> Any:
    """Load the project DBC with cantools (cached).

    Parameters
    ----------
    path : str, optional
        Defaults to ``$DUALBEACON_DBC`` or ``hal/protocol.dbc``.

    Raises
    ------
    LogError
        If the file is missing or does not parse.
    """
    import cantools

    p = path or os.environ.get("DUALBEACON_DBC") or str(DEFAULT_DBC)
    if p == str(DEFAULT_DBC):
        try:  # the HAL's own loaded database (same file, same frame-id mask)
            from hal import codec

            return codec.DB
        except Exception:
            pass
    try:
        return cantools.database.load_file(p)
    except FileNotFoundError as exc:
        raise LogError(f"DBC not found: {p}") from exc
    except Exception as exc:  # cantools raises several parse error types
        raise LogError(f"DBC {p} does not parse: {exc}") from exc


# --------------------------------------------------------------------------- lookup
_ROUTES: list[tuple[re.Pattern[str], Any]] = [
    (re.compile(r"^/plant/[^/]+/state$"), plant_state),
    (re.compile(r"^/robot/[^/]+/telemetry$"), telemetry),
    (re.compile(r"^/robot/[^/]+/beacon$"), beacon),
    (re.compile(r"^/robot/[^/]+/(imu|motor_cmd|encoders|motor_status|heartbeat)$"), None),
    (re.compile(r"^/robot/[^/]+/[^/]+$"), decoded_frame_generic),
    (re.compile(r"^/can/decode_errors$"), decode_error),
    (re.compile(r"^/can/[^/]+$"), can_frame),
    (re.compile(r"^/reference$"), reference),
    (re.compile(r"^/zenoh/rejected$"), zenoh_rejected),
    (re.compile(r"^/formation/gaps$"), formation_gaps),
    (re.compile(r"^/events$"), log),
    (re.compile(r"^/viz/scene$"), scene_update),
    (re.compile(r"^/tf$"), frame_transforms),
]


def schema_for_topic(topic: str) -> tuple[str, Schema]:
    """The ``(schema_name, schema)`` of a project topic.

    Parameters
    ----------
    topic : str
        E.g. ``/plant/A/state``, ``/can/vcan0``, ``/events``.

    Returns
    -------
    (str, dict or bytes)
        Decoded CAN topics (``/robot/<id>/<kind>``) get their DBC schema
        (:func:`decoded_kind`; the generic ``dualbeacon.DecodedFrame`` for an
        unknown kind or when the DBC cannot be loaded).

    Raises
    ------
    LogError
        For a topic the project does not define.
    """
    for pattern, fn in _ROUTES:
        m = pattern.match(topic)
        if m:
            return decoded_kind(m.group(1)) if fn is None else fn()
    raise LogError(f"no schema for MCAP topic {topic!r} (see tools/schemas.py for the channel list)")


#: Every schema function, for tests and ``dualbeacon log info``.
ALL_SCHEMAS = (plant_state, telemetry, beacon, reference, can_frame, decode_error, zenoh_rejected, decoded_frame_generic,
               formation_gaps, log, scene_update, frame_transforms)
