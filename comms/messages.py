"""Zenoh payloads and key expressions: the one source of truth for the Zenoh wire format.

Every payload starts with the same 4-byte header, then the timestamp:

=======  ======  =====================================================
offset   type    field
=======  ======  =====================================================
0        2s      magic ``b"DB"``
2        u8      version (:data:`VERSION`, currently 1)
3        u8      message type (:class:`MsgType`)
4        f64     ``timestamp_s``: sender's clock [s] (``time.time()``)
=======  ======  =====================================================

All integers and floats are little-endian with no padding (``struct`` format
strings start with ``<``). The full layouts are in ``docs/zenoh.md`` and in
the ``*_STRUCT`` constants below.

Key expressions::

    dualbeacon/<fleet>/beacon/<robot>      Beacon, one key per car
    dualbeacon/<fleet>/reference           Reference, from ``dualbeacon remote``
    dualbeacon/<fleet>/telemetry/<robot>   Telemetry, for logging only
    dualbeacon/<fleet>/plant               PlantTruthBatch, the SITL plant's ground truth of every car
    dualbeacon/<fleet>/alive/<robot>       liveliness token of a car's session
    dualbeacon/<fleet>/command/<robot|all> Command, from the remote (arm, stop, kill, heartbeat)
    dualbeacon/<fleet>/ack/<robot>         CommandAck, a car's answer to a command

Decoders are pure and raise :class:`base.errors.BeaconRejected` with a
``reason`` from :data:`REJECT_REASONS`; the sequence check is stateful and
lives in :class:`comms.neighbours.BeaconValidator`.
"""
from __future__ import annotations

import enum
import json
import math
import re
import struct
from dataclasses import dataclass, field

from base.errors import BeaconRejected, ProtocolError

#: First two bytes of every payload.
MAGIC = b"DB"
#: Version of every layout in this module. A payload with another version is rejected.
VERSION = 1
#: Key-expression root.
ROOT = "dualbeacon"

#: Reasons a received payload is rejected (``BeaconRejected.reason``).
REJECT_REASONS = ("decode", "version", "non_finite", "sender_mismatch", "sequence")

#: Robot ids and fleet names: 1-16 letters, digits or ``_`` (as in the scenario schema).
ID_RE = re.compile(r"^[A-Za-z0-9_]{1,16}$")

HEADER_STRUCT = struct.Struct("<2sBB")
#: Beacon: header, timestamp_s f64, seq u32, robot_id 16s (UTF-8, NUL padded),
#: x_m, v_m_s, obs_x_m, obs_v_m_s f64, mode u8. 65 bytes.
BEACON_STRUCT = struct.Struct("<2sBBdI16sddddB")
#: Reference: header, timestamp_s f64, seq u32, x_m, v_m_s, a_m_s2 f64. 40 bytes.
REFERENCE_STRUCT = struct.Struct("<2sBBdIddd")
#: Telemetry head: header, timestamp_s f64, seq u32, robot_id 16s, mode u8,
#: body_len u32; then ``body_len`` bytes of UTF-8 JSON
#: ``{"fields": {name: float}, "missing_ids": [id, ...]}``. 37 bytes + body.
TELEMETRY_HEAD_STRUCT = struct.Struct("<2sBBdI16sBI")
#: PlantTruth head: header, timestamp_s f64 (the plant's simulated time), seq u32, n_cars u8;
#: then ``n_cars`` of :data:`CAR_TRUTH_STRUCT`. 17 bytes + 81 a car.
PLANT_TRUTH_HEAD_STRUCT = struct.Struct("<2sBBdIB")
#: One car in a PlantTruth: robot_id 16s, then the :data:`TRUTH_FIELDS` f64 in order, fallen u8. 81 bytes.
CAR_TRUTH_STRUCT = struct.Struct("<16s8dB")
#: PlantTruthBatch head: header, timestamp_s f64 (the plant's clock when it sent the batch), n_steps u8;
#: then ``n_steps`` times: sampled_s f64 (the plant's clock when it sampled that step), then the step's
#: whole PlantTruth payload (its own header included). 13 bytes + 8 + (17 + 81 a car) a step.
PLANT_TRUTH_BATCH_HEAD_STRUCT = struct.Struct("<2sBBdB")
_SAMPLED_STRUCT = struct.Struct("<d")
#: The float fields of a car's ground truth, in wire order (``dualbeacon.PlantState`` in the log).
TRUTH_FIELDS = ("x_m", "v_m_s", "pitch_rad", "pitch_rate_rad_s", "yaw_rad", "yaw_rate_rad_s",
                "torque_left_nm", "torque_right_nm")

SEQ_MAX = 2**32 - 1


class MsgType(enum.IntEnum):
    """Message type byte (offset 3)."""

    BEACON = 1
    REFERENCE = 2
    TELEMETRY = 3
    PLANT_TRUTH = 4
    PLANT_TRUTH_BATCH = 5
    COMMAND = 6
    COMMAND_ACK = 7


class SafetyMode(enum.IntEnum):
    """A car's safety mode, as carried in beacons and telemetry.

    STANDBY: not balancing, torque off. BALANCING: normal operation.
    DEGRADED: balancing, but one or more neighbours (or the reference) are
    stale. FAULT: a safety limit was crossed, torque cut. STOPPING: bringing
    itself to a controlled stop (e.g. hears no one and no reference).
    """

    STANDBY = 0
    BALANCING = 1
    DEGRADED = 2
    FAULT = 3
    STOPPING = 4
    HOLD = 5
    KILLED = 6


# --------------------------------------------------------------------------- keys

def _check_id(value: str, what: str) -> str:
    if not isinstance(value, str) or not ID_RE.match(value):
        raise ProtocolError(f"{what} {value!r} is not 1-16 letters, digits or _")
    return value


def fleet_wildcard(fleet: str) -> str:
    """``dualbeacon/<fleet>/**``: everything a fleet publishes (for recorders)."""
    return f"{ROOT}/{_check_id(fleet, 'fleet')}/**"


def beacon_key(fleet: str, robot: str) -> str:
    """``dualbeacon/<fleet>/beacon/<robot>``."""
    return f"{ROOT}/{_check_id(fleet, 'fleet')}/beacon/{_check_id(robot, 'robot id')}"


def beacon_wildcard(fleet: str) -> str:
    """``dualbeacon/<fleet>/beacon/*``: every car's beacon."""
    return f"{ROOT}/{_check_id(fleet, 'fleet')}/beacon/*"


def reference_key(fleet: str) -> str:
    """``dualbeacon/<fleet>/reference``."""
    return f"{ROOT}/{_check_id(fleet, 'fleet')}/reference"


def telemetry_key(fleet: str, robot: str) -> str:
    """``dualbeacon/<fleet>/telemetry/<robot>``."""
    return f"{ROOT}/{_check_id(fleet, 'fleet')}/telemetry/{_check_id(robot, 'robot id')}"


def plant_key(fleet: str) -> str:
    """``dualbeacon/<fleet>/plant``: the SITL plant's ground truth of every car, a :class:`PlantTruthBatch`
    every few steps."""
    return f"{ROOT}/{_check_id(fleet, 'fleet')}/plant"


def alive_key(fleet: str, robot: str) -> str:
    """``dualbeacon/<fleet>/alive/<robot>``: the car's liveliness token."""
    return f"{ROOT}/{_check_id(fleet, 'fleet')}/alive/{_check_id(robot, 'robot id')}"


def alive_wildcard(fleet: str) -> str:
    """``dualbeacon/<fleet>/alive/*``: every car's liveliness token."""
    return f"{ROOT}/{_check_id(fleet, 'fleet')}/alive/*"


def command_key(fleet: str, target: str) -> str:
    """``dualbeacon/<fleet>/command/<target>``: a command to car ``target``, or to every car (``all``)."""
    return f"{ROOT}/{_check_id(fleet, 'fleet')}/command/{_check_id(target, 'command target')}"


def ack_key(fleet: str, robot: str) -> str:
    """``dualbeacon/<fleet>/ack/<robot>``: the car's answers to commands."""
    return f"{ROOT}/{_check_id(fleet, 'fleet')}/ack/{_check_id(robot, 'robot id')}"


def ack_wildcard(fleet: str) -> str:
    """``dualbeacon/<fleet>/ack/*``: every car's answers."""
    return f"{ROOT}/{_check_id(fleet, 'fleet')}/ack/*"


def parse_key(key: str) -> tuple[str, str, str | None]:
    """Split a key into ``(fleet, kind, robot)``.

    Parameters
    ----------
    key : str
        e.g. ``dualbeacon/fleet0/beacon/A``.

    Returns
    -------
    tuple of (str, str, str or None)
        fleet, kind (``beacon``, ``reference``, ``telemetry``, ``alive``, ``plant``, ``command``, ``ack``) and
        robot id (None for ``reference`` and ``plant``).

    Raises
    ------
    ProtocolError
        When the key is not one of this module's keys.
    """
    parts = str(key).split("/")
    if len(parts) == 3 and parts[0] == ROOT and parts[2] in ("reference", "plant") and ID_RE.match(parts[1]):
        return parts[1], parts[2], None
    if (len(parts) == 4 and parts[0] == ROOT and parts[2] in ("beacon", "telemetry", "alive", "command", "ack")
            and ID_RE.match(parts[1]) and ID_RE.match(parts[3])):
        return parts[1], parts[2], parts[3]
    raise ProtocolError(f"not a dualbeacon key: {key!r}")


# --------------------------------------------------------------------------- messages

@dataclass(frozen=True, init=False)
class Beacon:
    """A car's beacon: what its neighbours' observers consume.

    Parameters
    ----------
    timestamp_s : float
        Sender's clock when the beacon was made [s].
    robot_id : str
        Sender; must match the last chunk of the key it is published on.
    seq : int
        Sequence number, strictly increasing per sender (u32).
    x_m : float
        Measured wheel-axle position along the track [m].
    v_m_s : float
        Measured speed [m/s].
    obs_x_m : float
        Distributed-observer state: desired position x_hat [m].
    obs_v_m_s : float
        Distributed-observer state: desired speed v_hat [m/s].
    mode : SafetyMode
        Sender's safety mode.
    """

    timestamp_s: float
    robot_id: str
    seq: int
    x_m: float
    v_m_s: float
    obs_x_m: float
    obs_v_m_s: float
    mode: SafetyMode = SafetyMode.BALANCING

    def __init__(self, timestamp_s: float, robot_id: str, seq: int, x_m: float, v_m_s: float, obs_x_m: float,
                 obs_v_m_s: float, mode: SafetyMode = SafetyMode.BALANCING) -> None:
        # The dataclass's frozen __init__ sets each field through object.__setattr__: 8 calls, ~1 us warm
        # and ~10x that cold, on the beacon path of every cycle that sends one. One dict does the same.
        object.__setattr__(self, "__dict__", {"timestamp_s": timestamp_s, "robot_id": robot_id, "seq": seq,
                                              "x_m": x_m, "v_m_s": v_m_s, "obs_x_m": obs_x_m,
                                              "obs_v_m_s": obs_v_m_s, "mode": mode})


@dataclass(frozen=True)
class Reference:
    """Remote-control reference, sent aperiodically.

    Receivers integrate it forward between updates
    (:class:`comms.remote.ReferenceIntegrator`), so it carries the position
    and speed at its timestamp.

    Parameters
    ----------
    timestamp_s : float
        Sender's clock [s].
    seq : int
        Sequence number, strictly increasing (u32).
    x_m : float
        Reference position x_r at ``timestamp_s`` [m].
    v_m_s : float
        Reference speed v_r at ``timestamp_s`` [m/s].
    a_m_s2 : float, optional
        Reference acceleration [m/s^2] (0 for the piecewise-constant speed profiles).
    """

    timestamp_s: float
    seq: int
    x_m: float
    v_m_s: float
    a_m_s2: float = 0.0


@dataclass(frozen=True)
class Telemetry:
    """A car's internal state, for logging (never used for control).

    Parameters
    ----------
    timestamp_s : float
        Sender's clock [s].
    robot_id : str
        Sender.
    seq : int
        Sequence number (u32).
    mode : SafetyMode
        Safety mode.
    missing_ids : tuple of str
        Neighbours currently stale (non-empty when DEGRADED).
    fields : dict of str to float
        Flat named values; names carry units (``pitch_rad``, ``u_n_m``).
        Non-finite values are allowed (they are logged as they are).
    """

    timestamp_s: float
    robot_id: str
    seq: int
    mode: SafetyMode = SafetyMode.BALANCING
    missing_ids: tuple[str, ...] = ()
    fields: dict[str, float] = field(default_factory=dict)


@dataclass(frozen=True)
class CarTruth:
    """One car's ground truth in a :class:`PlantTruth` (SI units; the fields of ``dualbeacon.PlantState``).

    Parameters
    ----------
    robot_id : str
    x_m, v_m_s : float
        Wheel-axle position along the track [m] and speed [m/s].
    pitch_rad, pitch_rate_rad_s : float
        Body pitch [rad] (0 upright, + leaning forward) and its rate [rad/s].
    yaw_rad, yaw_rate_rad_s : float
        Heading [rad] and its rate [rad/s].
    torque_left_nm, torque_right_nm : float
        Wheel torques applied [N m].
    fallen : bool
        The car lies on the ground.
    """

    robot_id: str
    x_m: float
    v_m_s: float
    pitch_rad: float
    pitch_rate_rad_s: float
    yaw_rad: float
    yaw_rate_rad_s: float
    torque_left_nm: float
    torque_right_nm: float
    fallen: bool = False

    def fields(self) -> dict[str, float | bool]:
        """The ``dualbeacon.PlantState`` fields, without the timestamp."""
        return {k: getattr(self, k) for k in (*TRUTH_FIELDS, "fallen")}


@dataclass(frozen=True)
class PlantTruth:
    """The SITL plant's ground truth of every car at one step (for the log, never for control).

    Parameters
    ----------
    timestamp_s : float
        The plant's simulated time [s].
    seq : int
        Step number (u32), one message a control period.
    cars : tuple of CarTruth
        Every car, in scenario order (at most 255).
    """

    timestamp_s: float
    seq: int
    cars: tuple[CarTruth, ...]


@dataclass(frozen=True)
class PlantTruthBatch:
    """Consecutive steps of the SITL plant's ground truth in one message.

    The plant sends one every few control periods (one Zenoh message a step cost all processes
    together ~0.1 ms of CPU a step, most of it in the per-message path: publisher thread, Zenoh, the
    recorder's receive). Each step keeps its own time, so the log loses nothing.

    Parameters
    ----------
    timestamp_s : float
        The plant's clock when it sent the batch [s] (``time.time()``).
    steps : tuple of PlantTruth
        1..255 steps, oldest first.
    sampled_s : tuple of float
        For each step, the plant's clock when it sampled that step [s] (``time.time()``): the
        recorder logs the step at this time, not at the batch's arrival.
    """

    timestamp_s: float
    steps: tuple[PlantTruth, ...]
    sampled_s: tuple[float, ...]


# --------------------------------------------------------------------------- encode

#: Checked robot ids -> their ASCII bytes (encode fast path); bounded like the decode caches.
_ID_BYTES_CACHE: dict[str, bytes] = {}
_BEACON_PACK = BEACON_STRUCT.pack


def _id_bytes(robot_id: str) -> bytes:
    raw = _check_id(robot_id, "robot id").encode("ascii")
    if type(robot_id) is str and len(_ID_BYTES_CACHE) < _CACHE_MAX:
        _ID_BYTES_CACHE[robot_id] = raw
    return raw


def _check_seq(seq: int) -> int:
    if not isinstance(seq, int) or not 0 <= seq <= SEQ_MAX:
        raise ProtocolError(f"seq {seq!r} is not a u32")
    return seq


def encode_beacon(b: Beacon) -> bytes:
    """Encode a :class:`Beacon` (65 bytes).

    Raises
    ------
    ProtocolError
        Bad robot id, sequence out of u32 range, or unknown mode.
    """
    # Fast path (the firmware's beacons): an id already checked once, a SafetyMode, a plain int seq
    # in range. The bytes are the same as the checked path's; anything else takes that path.
    rid = _ID_BYTES_CACHE.get(b.robot_id)
    seq, mode = b.seq, b.mode
    if rid is not None and type(mode) is SafetyMode and type(seq) is int and 0 <= seq <= SEQ_MAX:
        try:
            # 'd' converts exactly as float() does (anything pack refuses takes the checked path)
            return _BEACON_PACK(MAGIC, VERSION, 1, b.timestamp_s, seq, rid, b.x_m, b.v_m_s, b.obs_x_m,
                                b.obs_v_m_s, mode)
        except (struct.error, ValueError, TypeError):
            pass
    try:
        return BEACON_STRUCT.pack(MAGIC, VERSION, MsgType.BEACON, float(b.timestamp_s), _check_seq(b.seq),
                                  _id_bytes(b.robot_id), float(b.x_m), float(b.v_m_s), float(b.obs_x_m),
                                  float(b.obs_v_m_s), int(SafetyMode(b.mode)))
    except (struct.error, ValueError, TypeError) as exc:
        raise ProtocolError(f"cannot encode beacon: {exc}") from exc


def encode_reference(r: Reference) -> bytes:
    """Encode a :class:`Reference` (40 bytes).

    Raises
    ------
    ProtocolError
        Sequence out of u32 range or a non-number field.
    """
    try:
        return REFERENCE_STRUCT.pack(MAGIC, VERSION, MsgType.REFERENCE, float(r.timestamp_s), _check_seq(r.seq),
                                     float(r.x_m), float(r.v_m_s), float(r.a_m_s2))
    except (struct.error, ValueError, TypeError) as exc:
        raise ProtocolError(f"cannot encode reference: {exc}") from exc


def encode_telemetry(t: Telemetry) -> bytes:
    """Encode a :class:`Telemetry` (37-byte head + compact JSON body).

    Raises
    ------
    ProtocolError
        Bad robot id, sequence, mode, or a field value that is not a number.
    """
    try:
        body = json.dumps({"fields": {str(k): float(v) for k, v in t.fields.items()},
                           "missing_ids": [_check_id(m, "missing id") for m in t.missing_ids]},
                          separators=(",", ":"), sort_keys=True, allow_nan=True).encode("utf-8")
        head = TELEMETRY_HEAD_STRUCT.pack(MAGIC, VERSION, MsgType.TELEMETRY, float(t.timestamp_s),
                                          _check_seq(t.seq), _id_bytes(t.robot_id), int(SafetyMode(t.mode)),
                                          len(body))
    except (struct.error, ValueError, TypeError) as exc:
        raise ProtocolError(f"cannot encode telemetry: {exc}") from exc
    return head + body


def encode_plant_truth(t: PlantTruth) -> bytes:
    """Encode a :class:`PlantTruth` (17 bytes + 81 a car). Non-finite values travel as they are.

    Raises
    ------
    ProtocolError
        Bad robot id, sequence, more than 255 cars, or a value that is not a number.
    """
    try:
        head = PLANT_TRUTH_HEAD_STRUCT.pack(MAGIC, VERSION, MsgType.PLANT_TRUTH, float(t.timestamp_s),
                                            _check_seq(t.seq), len(t.cars))
        pack = CAR_TRUTH_STRUCT.pack
        return head + b"".join(pack(_id_bytes(c.robot_id), c.x_m, c.v_m_s, c.pitch_rad, c.pitch_rate_rad_s,
                                    c.yaw_rad, c.yaw_rate_rad_s, c.torque_left_nm, c.torque_right_nm,
                                    bool(c.fallen)) for c in t.cars)
    except (struct.error, ValueError, TypeError) as exc:
        raise ProtocolError(f"cannot encode plant truth: {exc}") from exc


def encode_plant_truth_batch(b: PlantTruthBatch) -> bytes:
    """Encode a :class:`PlantTruthBatch` (13 bytes + 8 + a :class:`PlantTruth` a step).

    Raises
    ------
    ProtocolError
        No step or more than 255, a ``sampled_s`` for each step missing, or a bad step
        (:func:`encode_plant_truth`).
    """
    if not 1 <= len(b.steps) <= 255 or len(b.sampled_s) != len(b.steps):
        raise ProtocolError(f"cannot encode a plant truth batch of {len(b.steps)} step(s) and "
                            f"{len(b.sampled_s)} sample time(s): 1..255 of each, as many of one as of the other")
    try:
        head = PLANT_TRUTH_BATCH_HEAD_STRUCT.pack(MAGIC, VERSION, MsgType.PLANT_TRUTH_BATCH, float(b.timestamp_s),
                                                  len(b.steps))
        pack = _SAMPLED_STRUCT.pack
        return head + b"".join(pack(float(t)) + encode_plant_truth(step) for t, step in zip(b.sampled_s, b.steps))
    except (struct.error, ValueError, TypeError) as exc:
        raise ProtocolError(f"cannot encode plant truth batch: {exc}") from exc


# --------------------------------------------------------------------------- decode

def _header(payload: bytes, expected: MsgType, size: int, exact: bool = True) -> None:
    if not isinstance(payload, (bytes, bytearray, memoryview)):
        raise BeaconRejected("decode", f"payload is {type(payload).__name__}, not bytes")
    if len(payload) < HEADER_STRUCT.size:
        raise BeaconRejected("decode", f"{len(payload)} bytes is shorter than the header")
    magic, version, mtype = HEADER_STRUCT.unpack_from(payload)
    if magic != MAGIC:
        raise BeaconRejected("decode", f"bad magic {bytes(magic)!r}")
    if version != VERSION:
        raise BeaconRejected("version", f"version {version}, this build reads {VERSION}")
    if mtype != expected:
        raise BeaconRejected("decode", f"message type {mtype}, expected {int(expected)} ({expected.name})")
    if (len(payload) != size) if exact else (len(payload) < size):
        raise BeaconRejected("decode", f"{len(payload)} bytes, expected {size}")


_ID_CACHE: dict[bytes, str] = {}
_KEY_CACHE: dict[tuple[str, str], str | None] = {}
#: Beacon keys already parsed -> their robot id (the decode fast path's one lookup).
_BEACON_KEY_CACHE: dict[str, str | None] = {}
_MODES = tuple(SafetyMode)
_N_MODES = len(_MODES)
_BEACON_UNPACK = BEACON_STRUCT.unpack
_CACHE_MAX = 4096


def _robot_id(raw: bytes) -> str:
    hit = _ID_CACHE.get(raw)
    if hit is not None:
        return hit
    s = _robot_id_slow(raw)
    if len(_ID_CACHE) < _CACHE_MAX:
        _ID_CACHE[raw] = s
    return s


def _robot_id_slow(raw: bytes) -> str:
    rid = raw.rstrip(b"\0")
    try:
        s = rid.decode("ascii")
    except UnicodeDecodeError as exc:
        raise BeaconRejected("decode", "robot id is not ASCII") from exc
    if b"\0" in rid or not ID_RE.match(s):
        raise BeaconRejected("decode", f"robot id {s!r} is not 1-16 letters, digits or _")
    return s


def _mode(raw: int) -> SafetyMode:
    if 0 <= raw < len(_MODES) and _MODES[raw] == raw:
        return _MODES[raw]
    try:
        return SafetyMode(raw)
    except ValueError as exc:
        raise BeaconRejected("decode", f"unknown safety mode {raw}") from exc


def _finite(**values: float) -> None:
    for name, v in values.items():
        if not math.isfinite(v):
            raise BeaconRejected("non_finite", f"{name} = {v}")


def _key_robot(key: str, kind: str) -> str | None:
    ck = (key, kind)
    if ck in _KEY_CACHE:
        return _KEY_CACHE[ck]
    robot = _key_robot_slow(key, kind)  # raises for a wrong key: never cached
    if len(_KEY_CACHE) < _CACHE_MAX:
        _KEY_CACHE[ck] = robot
    return robot


def _key_robot_slow(key: str, kind: str) -> str | None:
    try:
        _, k, robot = parse_key(key)
    except ProtocolError as exc:
        raise BeaconRejected("sender_mismatch", f"key {key!r} is not a {kind} key") from exc
    if k != kind:
        raise BeaconRejected("sender_mismatch", f"key {key!r} is not a {kind} key")
    return robot


def decode_beacon(payload: bytes, key: str | None = None) -> Beacon:
    """Decode and check a beacon (pure; no sequence check).

    Parameters
    ----------
    payload : bytes
        Received bytes.
    key : str or None
        Key it arrived on. When given, its last chunk must equal the beacon's
        ``robot_id``.

    Returns
    -------
    Beacon

    Raises
    ------
    BeaconRejected
        ``reason`` is ``decode`` (length, magic, type, id, mode), ``version``,
        ``non_finite`` or ``sender_mismatch``.
    """
    # Fast path for the common, valid case: one unpack, cached id and key checks.
    # Anything unusual falls through to the step-by-step checks for the reason.
    try:
        magic, version, mtype, ts, seq, rid, x, v, ox, ov, mode = _BEACON_UNPACK(payload)
    except (struct.error, TypeError):
        return _decode_beacon_checked(payload, key)
    robot = _ID_CACHE.get(rid)
    # 0 * sum is 0 only when every value is finite (NaN or inf make it NaN); a sum that merely
    # overflows takes the checked path, which tests each value. One expression instead of five
    # isfinite calls: what costs here is each step run cold, ~1 us apiece after an idle period.
    if (magic != MAGIC or version != VERSION or mtype != 1 or robot is None or mode >= _N_MODES
            or 0.0 * (ts + x + v + ox + ov) != 0.0
            or (key is not None and _BEACON_KEY_CACHE.get(key) != robot)):
        return _decode_beacon_checked(payload, key)
    return Beacon(ts, robot, seq, x, v, ox, ov, _MODES[mode])


def _decode_beacon_checked(payload: bytes, key: str | None) -> Beacon:
    """Full step-by-step checks: gives the precise rejection reason."""
    _header(payload, MsgType.BEACON, BEACON_STRUCT.size)
    _, _, _, ts, seq, rid, x, v, ox, ov, mode = BEACON_STRUCT.unpack(payload)
    robot = _robot_id(rid)
    m = _mode(mode)
    isf = math.isfinite
    if not (isf(ts) and isf(x) and isf(v) and isf(ox) and isf(ov)):
        _finite(timestamp_s=ts, x_m=x, v_m_s=v, obs_x_m=ox, obs_v_m_s=ov)
    if key is not None:
        key_robot = _key_robot(key, "beacon")
        if key_robot != robot:
            raise BeaconRejected("sender_mismatch", f"beacon from {robot!r} on key {key!r}")
        if type(key) is str and len(_BEACON_KEY_CACHE) < _CACHE_MAX:
            _BEACON_KEY_CACHE[key] = key_robot
    return Beacon(ts, robot, seq, x, v, ox, ov, m)


def decode_reference(payload: bytes, key: str | None = None) -> Reference:
    """Decode and check a reference (pure; no sequence check).

    Parameters
    ----------
    payload : bytes
        Received bytes.
    key : str or None
        Key it arrived on; when given it must be a reference key.

    Returns
    -------
    Reference

    Raises
    ------
    BeaconRejected
        ``decode``, ``version``, ``non_finite`` or ``sender_mismatch``.
    """
    _header(payload, MsgType.REFERENCE, REFERENCE_STRUCT.size)
    _, _, _, ts, seq, x, v, a = REFERENCE_STRUCT.unpack(payload)
    _finite(timestamp_s=ts, x_m=x, v_m_s=v, a_m_s2=a)
    if key is not None:
        _key_robot(key, "reference")
    return Reference(ts, seq, x, v, a)


def decode_telemetry(payload: bytes, key: str | None = None, kind: str = "telemetry") -> Telemetry:
    """Decode a telemetry message (non-finite field values are allowed).

    Parameters
    ----------
    payload : bytes
        Received bytes.
    key : str or None
        Key it arrived on; when given its last chunk must equal ``robot_id``.
    kind : str
        The key's kind: ``telemetry``, or ``plant`` for the plant's ground truth (same payload).

    Returns
    -------
    Telemetry

    Raises
    ------
    BeaconRejected
        ``decode``, ``version``, ``non_finite`` (timestamp only) or ``sender_mismatch``.
    """
    _header(payload, MsgType.TELEMETRY, TELEMETRY_HEAD_STRUCT.size, exact=False)
    _, _, _, ts, seq, rid, mode, n = TELEMETRY_HEAD_STRUCT.unpack_from(payload)
    robot = _robot_id(rid)
    m = _mode(mode)
    _finite(timestamp_s=ts)
    if len(payload) != TELEMETRY_HEAD_STRUCT.size + n:
        raise BeaconRejected("decode", f"{len(payload)} bytes, head says {TELEMETRY_HEAD_STRUCT.size + n}")
    try:
        body = json.loads(bytes(payload[TELEMETRY_HEAD_STRUCT.size:]).decode("utf-8"))
        fields = {str(k): float(v) for k, v in body["fields"].items()}
        missing = tuple(body["missing_ids"])
    except (ValueError, KeyError, TypeError, AttributeError) as exc:
        raise BeaconRejected("decode", f"telemetry body: {exc}") from exc
    if not all(isinstance(i, str) and ID_RE.match(i) for i in missing):
        raise BeaconRejected("decode", "telemetry missing_ids are not robot ids")
    if key is not None and _key_robot(key, kind) != robot:
        raise BeaconRejected("sender_mismatch", f"{kind} from {robot!r} on key {key!r}")
    return Telemetry(ts, robot, seq, m, missing, fields)


def decode_plant_truth(payload: bytes) -> PlantTruth:
    """Decode a :class:`PlantTruth` (non-finite car values are allowed: a diverged simulation is logged).

    Raises
    ------
    BeaconRejected
        ``decode`` (wrong size, bad robot id, a fallen flag other than 0/1), ``version`` or
        ``non_finite`` (timestamp only).
    """
    _header(payload, MsgType.PLANT_TRUTH, PLANT_TRUTH_HEAD_STRUCT.size, exact=False)
    _, _, _, ts, seq, n = PLANT_TRUTH_HEAD_STRUCT.unpack_from(payload)
    _finite(timestamp_s=ts)
    size = PLANT_TRUTH_HEAD_STRUCT.size + n * CAR_TRUTH_STRUCT.size
    if len(payload) != size:
        raise BeaconRejected("decode", f"{len(payload)} bytes, {n} car(s) make {size}")
    cars = []
    for rid, *vals, fallen in CAR_TRUTH_STRUCT.iter_unpack(bytes(payload[PLANT_TRUTH_HEAD_STRUCT.size:])):
        if fallen > 1:
            raise BeaconRejected("decode", f"fallen flag {fallen}")
        cars.append(CarTruth(_robot_id(rid), *vals, fallen=bool(fallen)))
    return PlantTruth(ts, seq, tuple(cars))


def decode_plant_truth_batch(payload: bytes) -> PlantTruthBatch:
    """Decode a :class:`PlantTruthBatch`.

    Raises
    ------
    BeaconRejected
        ``decode`` (no step, a step cut short or bytes left over, or a step :func:`decode_plant_truth`
        rejects for that reason), ``version``, or ``non_finite`` (a timestamp or sample time).
    """
    _header(payload, MsgType.PLANT_TRUTH_BATCH, PLANT_TRUTH_BATCH_HEAD_STRUCT.size, exact=False)
    _, _, _, ts, n = PLANT_TRUTH_BATCH_HEAD_STRUCT.unpack_from(payload)
    _finite(timestamp_s=ts)
    if n == 0:
        raise BeaconRejected("decode", "a plant truth batch of no step")
    raw = bytes(payload)
    at, steps, sampled = PLANT_TRUTH_BATCH_HEAD_STRUCT.size, [], []
    head = _SAMPLED_STRUCT.size + PLANT_TRUTH_HEAD_STRUCT.size
    for i in range(n):
        if len(raw) < at + head:
            raise BeaconRejected("decode", f"{len(raw)} bytes: step {i + 1} of {n} is cut short")
        (t,) = _SAMPLED_STRUCT.unpack_from(raw, at)
        _finite(sampled_s=t)
        size = PLANT_TRUTH_HEAD_STRUCT.size + raw[at + head - 1] * CAR_TRUTH_STRUCT.size
        start = at + _SAMPLED_STRUCT.size
        steps.append(decode_plant_truth(raw[start:start + size]))
        sampled.append(t)
        at = start + size
    if at != len(raw):
        raise BeaconRejected("decode", f"{len(raw) - at} byte(s) after the last of {n} step(s)")
    return PlantTruthBatch(ts, tuple(steps), tuple(sampled))


# --------------------------------------------------------------------------- fleet commands

#: The target of a command to every car (a robot may not be named so: its key would be everyone's).
ALL = "all"
#: Command: header, timestamp_s f64, seq u32, command u8 (:class:`CommandKind`), target 16s (robot id or
#: ``all``). 33 bytes.
COMMAND_STRUCT = struct.Struct("<2sBBdIB16s")
#: CommandAck: header, timestamp_s f64, seq u32 (the car's), command_seq u32 (the command answered),
#: robot_id 16s, command u8, accepted u8, reason 24s (UTF-8, NUL padded: ``ok`` or the failed check).
#: 62 bytes.
COMMAND_ACK_STRUCT = struct.Struct("<2sBBdII16sBB24s")


class CommandKind(enum.IntEnum):
    """What a :class:`Command` asks. HEARTBEAT asks nothing: the remote is alive (the cars' dead-man)."""

    HEARTBEAT = 0
    ARM = 1
    STOP = 2
    KILL = 3


@dataclass(frozen=True)
class Command:
    """A fleet command from the remote (signed with its Ed25519 key).

    Parameters
    ----------
    timestamp_s : float
        Sender's clock [s] (lockstep: the simulated time at which it applies).
    seq : int
        Sequence number, increasing per remote (u32).
    command : CommandKind
    target : str
        A robot id, or :data:`ALL`; must equal the last chunk of its key.
    """

    timestamp_s: float
    seq: int
    command: CommandKind
    target: str = ALL


@dataclass(frozen=True)
class CommandAck:
    """A car's answer to a command: accepted, or refused with the pre-arm check that failed.

    Parameters
    ----------
    timestamp_s : float
        The car's clock [s].
    seq : int
        The car's ack sequence number (u32).
    command_seq : int
        The :class:`Command`'s seq it answers.
    robot_id : str
    command : CommandKind
    accepted : bool
    reason : str
        ``ok``, or why not (e.g. ``not_upright``), at most 24 ASCII characters.
    """

    timestamp_s: float
    seq: int
    command_seq: int
    robot_id: str
    command: CommandKind
    accepted: bool
    reason: str = "ok"


def encode_command(c: Command) -> bytes:
    """Encode a :class:`Command` (33 bytes).

    Raises
    ------
    ProtocolError
        Bad target, sequence or command.
    """
    try:
        return COMMAND_STRUCT.pack(MAGIC, VERSION, MsgType.COMMAND, float(c.timestamp_s), _check_seq(c.seq),
                                   int(CommandKind(c.command)), _check_id(c.target, "command target").encode())
    except (struct.error, ValueError, TypeError) as exc:
        raise ProtocolError(f"cannot encode command: {exc}") from exc


def decode_command(payload: bytes, key: str | None = None) -> Command:
    """Decode and check a :class:`Command` (pure).

    Parameters
    ----------
    payload : bytes
    key : str or None
        The key it arrived on; when given its last chunk must be the command's target.

    Raises
    ------
    BeaconRejected
        ``decode`` (length, magic, type, command, target), ``version``, ``non_finite`` or ``sender_mismatch``.
    """
    _header(payload, MsgType.COMMAND, COMMAND_STRUCT.size)
    _, _, _, ts, seq, kind, raw = COMMAND_STRUCT.unpack(payload)
    _finite(timestamp_s=ts)
    try:
        command = CommandKind(kind)
    except ValueError as exc:
        raise BeaconRejected("decode", f"unknown command {kind}") from exc
    target = _robot_id(raw)
    if key is not None and _key_robot(key, "command") != target:
        raise BeaconRejected("sender_mismatch", f"command to {target!r} on key {key!r}")
    return Command(ts, seq, command, target)


def encode_command_ack(a: CommandAck) -> bytes:
    """Encode a :class:`CommandAck` (62 bytes).

    Raises
    ------
    ProtocolError
        Bad robot id, sequence, command, or a reason that is not 1-24 ASCII characters.
    """
    try:
        reason = str(a.reason).encode("ascii")
        if not 1 <= len(reason) <= 24 or b"\0" in reason:
            raise ValueError(f"reason {a.reason!r} is not 1-24 ASCII characters")
        return COMMAND_ACK_STRUCT.pack(MAGIC, VERSION, MsgType.COMMAND_ACK, float(a.timestamp_s), _check_seq(a.seq),
                                       _check_seq(a.command_seq), _id_bytes(a.robot_id), int(CommandKind(a.command)),
                                       bool(a.accepted), reason)
    except (struct.error, ValueError, TypeError, UnicodeEncodeError) as exc:
        raise ProtocolError(f"cannot encode command ack: {exc}") from exc


def decode_command_ack(payload: bytes, key: str | None = None) -> CommandAck:
    """Decode a :class:`CommandAck`.

    Raises
    ------
    BeaconRejected
        ``decode``, ``version``, ``non_finite`` or ``sender_mismatch`` (its key names another car).
    """
    _header(payload, MsgType.COMMAND_ACK, COMMAND_ACK_STRUCT.size)
    _, _, _, ts, seq, cseq, rid, kind, accepted, reason = COMMAND_ACK_STRUCT.unpack(payload)
    _finite(timestamp_s=ts)
    robot = _robot_id(rid)
    try:
        command, why = CommandKind(kind), reason.rstrip(b"\0").decode("ascii")
    except (ValueError, UnicodeDecodeError) as exc:
        raise BeaconRejected("decode", f"command ack: {exc}") from exc
    if accepted > 1 or not why:
        raise BeaconRejected("decode", f"command ack flag {accepted}, reason {why!r}")
    if key is not None and _key_robot(key, "ack") != robot:
        raise BeaconRejected("sender_mismatch", f"ack from {robot!r} on key {key!r}")
    return CommandAck(ts, seq, cseq, robot, command, bool(accepted), why)
