"""Pure typed codecs of the dualbeacon CAN protocol: :class:`hal.frames` messages <-> :class:`Frame`.

``encode_motor_command(cmd, counter) -> Frame``, ``decode(frame) -> Message`` and their kin pack
through the generated functions of :mod:`hal.fastpath` (proven equal to cantools) and protect the
safety frames with the E2E CRC and counter of :mod:`hal.crc`; the layout is :mod:`hal.dbc`'s.

Encoding rules
    * Out-of-range physical values are **clipped** to the DBC signal's
      ``[minimum, maximum]`` before scaling, then rounded half-to-even as
      cantools does (``round((value - offset) / scale)``).
    * Wrapping signals (DBC signal attribute ``Wrapping = 1``: the encoder
      counts) are wrapped modulo ``2**length`` into the signed range instead.
    * NaN is rejected with :class:`base.errors.ProtocolError`.

Decoding checks id, flags, length and CRC, and that an enum signal holds a value of its ``VAL_``
table; the rolling counter needs state, so :class:`hal.e2e.E2EReceiver` checks it.

This module also re-exports the names callers outside hal/ took from it before the split
(:mod:`hal.dbc`, :mod:`hal.crc`, ``E2EReceiver`` and ``decode_signals``).
"""
from __future__ import annotations

from typing import Any, Callable

from base.errors import FrameRejected, ProtocolError
from hal.crc import crc8_j1850, crc_prefix, crc_tail, data_id_bytes, e2e_crc
from hal.dbc import (
    COMMAND_MASK,
    DB,
    DB_NODES,
    DBC_PATH,
    ENCODERS,
    FAULT_SIGNALS,
    HEARTBEAT_BY_ROLE,
    HEARTBEAT_PERIOD_S,
    IMU,
    MAX_NODE_ID,
    MAX_STANDARD_ID,
    MESSAGES,
    MESSAGES_BY_COMMAND,
    MIN_NODE_ID,
    MOTOR_COMMAND,
    MOTOR_STATUS,
    NODE_SHIFT,
    PROTOCOL_VERSION,
    MessageInfo,
    SignalInfo,
    arbitration_id,
    commands_sent_by,
    message_info,
    signal_info,
    split_id,
)
from hal.fastpath import pack_function, unpack_function
from hal.frames import (
    STATE_ENUM_BY_ROLE,
    DriverState,
    EncoderSample,
    FaultFlags,
    FirmwareState,
    Frame,
    Heartbeat,
    ImuSample,
    Message,
    MotorCommand,
    MotorStatus,
    NodeRole,
    SensorNodeState,
)

REJECT_REASONS: tuple[str, ...] = (
    "unknown_id",
    "extended_id",
    "remote_frame",
    "error_frame",
    "wrong_length",
    "bad_crc",
    "repeated_counter",
    "skipped_counter",
    "bad_value",
)
"""Every reason :func:`decode` or :class:`hal.e2e.E2EReceiver` can reject a frame for."""


# ------------------------------------------------------------------- packing
_CMD_SIGS = ("torque_left_nm", "torque_right_nm", "enable")
_IMU_SIGS = ("gyro_pitch_rad_s", "gyro_yaw_rad_s", "accel_x_m_s2", "accel_z_m_s2")
_ENC_SIGS = ("left_counts", "right_counts")
_STATUS_SIGS = ("state", *(n for n, _ in FAULT_SIGNALS), "torque_left_measured_nm",
                "torque_right_measured_nm", "bus_voltage_v")
_HB_SIGS = ("state", "protocol_version", "uptime_ms")
_SIGS = {MOTOR_COMMAND: _CMD_SIGS, IMU: _IMU_SIGS, ENCODERS: _ENC_SIGS, MOTOR_STATUS: _STATUS_SIGS,
         **{n: _HB_SIGS for n in HEARTBEAT_BY_ROLE.values()}}
"""The signals each typed message carries, in the order its pack/unpack functions take them."""
_PACK = {name: pack_function(name, sigs) for name, sigs in _SIGS.items()}
_UNPACK = {name: unpack_function(name, sigs) for name, sigs in _SIGS.items()}
_COUNTER_SHIFT = MESSAGES[MOTOR_COMMAND].signals["counter"].start
_COUNTER_MASK = MESSAGES[MOTOR_COMMAND].signals["counter"].mask

# node id -> (arbitration id, CRC state after the data id), per message.
_IDS: dict[str, dict[int, tuple[int, int]]] = {
    name: {n: (n << NODE_SHIFT | info.command, crc_prefix(n << NODE_SHIFT | info.command))
           for n in range(MIN_NODE_ID, MAX_NODE_ID + 1)}
    for name, info in MESSAGES.items()
}
_PREFIX: dict[int, int] = {arb: p for ids in _IDS.values() for arb, p in ids.values()}

def _ids(name: str, node_id: int) -> tuple[int, int]:
    try:
        return _IDS[name][node_id]
    except (KeyError, TypeError):
        raise ProtocolError(f"{name}: node_id must be an int in {MIN_NODE_ID}..{MAX_NODE_ID}, "
                            f"got {node_id!r}") from None


def _finish(info: MessageInfo, node_id: int, word: int, counter: int | None) -> Frame:
    arb, prefix = _ids(info.name, node_id)
    if info.safety:
        word |= (int(counter or 0) & _COUNTER_MASK) << _COUNTER_SHIFT
        data = word.to_bytes(8, "little")
        return Frame(arb, bytes((crc_tail(prefix, data),)) + data[1:])
    return Frame(arb, word.to_bytes(info.length, "little"))


# ------------------------------------------------------------------ encoders
_MC = MESSAGES[MOTOR_COMMAND]
_IM = MESSAGES[IMU]
_EN = MESSAGES[ENCODERS]
_ST = MESSAGES[MOTOR_STATUS]
_IDS_MC, _IDS_IM, _IDS_EN = _IDS[MOTOR_COMMAND], _IDS[IMU], _IDS[ENCODERS]
_PACK_MC, _PACK_IM, _PACK_EN = _PACK[MOTOR_COMMAND], _PACK[IMU], _PACK[ENCODERS]
if (_COUNTER_SHIFT, _COUNTER_MASK) != (8, 15) or not (_MC.safety and _IM.safety and _EN.safety):
    raise ProtocolError("the DBC's safety frames must follow the E2E profile 1 layout")


def encode_motor_command(cmd: MotorCommand, counter: int) -> Frame:
    """Encode a :class:`MotorCommand` (torques clipped to ±16 N·m).

    Parameters
    ----------
    cmd : MotorCommand
        The command; ``node_id`` 1..63.
    counter : int
        Rolling counter; only its low 4 bits are sent.

    Returns
    -------
    Frame
        8 bytes, CRC in byte 0.

    Raises
    ------
    ProtocolError
        NaN torque or a node id outside 1..63.
    """
    arb, prefix = _IDS_MC.get(cmd.node_id) or _ids(MOTOR_COMMAND, cmd.node_id)
    word = _PACK_MC(cmd.torque_left_nm, cmd.torque_right_nm, 1 if cmd.enable else 0) | (counter & 15) << 8
    data = word.to_bytes(8, "little")
    return Frame(arb, bytes((crc_tail(prefix, data),)) + data[1:])


def encode_imu(sample: ImuSample, counter: int) -> Frame:
    """Encode an :class:`ImuSample` (rates clipped to the DBC range ±8.19 rad/s, accels ±20.48 m/s²).

    Raises
    ------
    ProtocolError
        NaN value or bad node id.
    """
    arb, prefix = _IDS_IM.get(sample.node_id) or _ids(IMU, sample.node_id)
    word = _PACK_IM(sample.gyro_pitch_rad_s, sample.gyro_yaw_rad_s, sample.accel_x_m_s2,
                    sample.accel_z_m_s2) | (counter & 15) << 8
    data = word.to_bytes(8, "little")
    return Frame(arb, bytes((crc_tail(prefix, data),)) + data[1:])


def encode_encoders(sample: EncoderSample, counter: int) -> Frame:
    """Encode an :class:`EncoderSample`; counts are wrapped modulo 2**24 into the signed range.

    Raises
    ------
    ProtocolError
        NaN or infinite counts, or bad node id.
    """
    arb, prefix = _IDS_EN.get(sample.node_id) or _ids(ENCODERS, sample.node_id)
    word = _PACK_EN(sample.left_counts, sample.right_counts) | (counter & 15) << 8
    data = word.to_bytes(8, "little")
    return Frame(arb, bytes((crc_tail(prefix, data),)) + data[1:])


def encode_motor_status(status: MotorStatus) -> Frame:
    """Encode a :class:`MotorStatus` (no CRC/counter: not a safety frame).

    Raises
    ------
    ProtocolError
        NaN value or bad node id.
    """
    flags = int(status.fault_flags)
    values = (int(status.state), *(1 if flags & int(f) else 0 for _, f in FAULT_SIGNALS),
              status.torque_left_measured_nm, status.torque_right_measured_nm, status.bus_voltage_v)
    return _finish(_ST, status.node_id, _PACK[MOTOR_STATUS](*values), None)


def encode_heartbeat(hb: Heartbeat) -> Frame:
    """Encode a :class:`Heartbeat`; the command follows ``hb.role``, ``protocol_version`` is the DBC's.

    ``uptime_ms`` is sent modulo 2**32 (it wraps after 49.7 days).

    Raises
    ------
    ProtocolError
        Bad node id or role.
    """
    try:
        name = HEARTBEAT_BY_ROLE[NodeRole(hb.role)]
    except ValueError:
        raise ProtocolError(f"Heartbeat: unknown role {hb.role!r}") from None
    word = _PACK[name](int(hb.state), PROTOCOL_VERSION, int(hb.uptime_ms) & 0xFFFFFFFF)
    return _finish(MESSAGES[name], hb.node_id, word, None)


def encode(msg: Message, counter: int = 0) -> Frame:
    """Encode any protocol message (``counter`` is used by safety frames only)."""
    if isinstance(msg, MotorCommand):
        return encode_motor_command(msg, counter)
    if isinstance(msg, ImuSample):
        return encode_imu(msg, counter)
    if isinstance(msg, EncoderSample):
        return encode_encoders(msg, counter)
    if isinstance(msg, MotorStatus):
        return encode_motor_status(msg)
    if isinstance(msg, Heartbeat):
        return encode_heartbeat(msg)
    raise ProtocolError(f"not a protocol message: {type(msg).__name__}")


# ------------------------------------------------------------------ decoders
_UNPACK_MC, _UNPACK_IM, _UNPACK_EN = _UNPACK[MOTOR_COMMAND], _UNPACK[IMU], _UNPACK[ENCODERS]


def _build_cmd(node: int, word: int) -> MotorCommand:
    tl, tr, en = _UNPACK_MC(word)
    return MotorCommand(node, tl, tr, en == 1)


def _build_imu(node: int, word: int) -> ImuSample:
    return ImuSample(node, *_UNPACK_IM(word))


def _build_enc(node: int, word: int) -> EncoderSample:
    return EncoderSample(node, *_UNPACK_EN(word))


def _build_status(node: int, word: int) -> MotorStatus:
    v = _UNPACK[MOTOR_STATUS](word)
    try:
        state = DriverState(v[0])
    except ValueError:
        raise FrameRejected("bad_value", f"MotorStatus.state {v[0]}") from None
    flags = FaultFlags.NONE
    nf = len(FAULT_SIGNALS)
    for (_, f), bit in zip(FAULT_SIGNALS, v[1:1 + nf]):
        if bit:
            flags |= f
    return MotorStatus(node, state, flags, v[1 + nf], v[2 + nf], v[3 + nf])


def _heartbeat_builder(role: NodeRole) -> Callable[[int, list], Heartbeat]:
    enum_cls = STATE_ENUM_BY_ROLE[role]
    unpack = _UNPACK[HEARTBEAT_BY_ROLE[role]]

    def build(node: int, word: int) -> Heartbeat:
        v = unpack(word)
        try:
            state = enum_cls(v[0])
        except ValueError:
            raise FrameRejected("bad_value", f"{HEARTBEAT_BY_ROLE[role]}.state {v[0]}") from None
        return Heartbeat(node, role, state, v[2], v[1])

    return build


# command -> (MessageInfo, length, safety, builder(node, payload int) -> message)
_DECODERS: dict[int, tuple[MessageInfo, int, bool, Callable[[int, int], Message]]] = {
    info.command: (info, info.length, info.safety, build) for info, build in (
        (_MC, _build_cmd), (_IM, _build_imu), (_EN, _build_enc), (_ST, _build_status),
        *((MESSAGES[name], _heartbeat_builder(role)) for role, name in HEARTBEAT_BY_ROLE.items()))
}


def decode_checked(frame: Frame) -> tuple[Message, MessageInfo, int]:
    """:func:`decode`, with the message's DBC entry and the safety frame's counter (-1 for other frames)."""
    if frame.is_error_frame:
        raise FrameRejected("error_frame", f"class 0x{frame.arbitration_id:x}")
    if frame.is_remote_frame:
        raise FrameRejected("remote_frame", f"id 0x{frame.arbitration_id:x}")
    arb = frame.arbitration_id
    if frame.is_extended_id:
        raise FrameRejected("extended_id", f"id 0x{arb:x}")
    entry = _DECODERS.get(arb & COMMAND_MASK)
    node = arb >> NODE_SHIFT
    if entry is None or node < MIN_NODE_ID or node > MAX_NODE_ID:
        raise FrameRejected("unknown_id", f"id 0x{arb:x}")
    info, length, safety, build = entry
    data = frame.data
    n = len(data)
    if n != length or (frame.dlc is not None and frame.dlc != n):
        raise FrameRejected("wrong_length", f"{info.name} needs {length} bytes, got {n} (dlc {frame.dlc})")
    counter = -1
    if safety:
        if data[0] != crc_tail(_PREFIX[arb], data):
            raise FrameRejected("bad_crc", f"{info.name} id 0x{arb:x}")
        counter = data[1] & 15
    return build(node, int.from_bytes(data, "little")), info, counter


def decode(frame: Frame) -> Message:
    """Decode one frame into its typed message, checking id, flags, length and CRC.

    The rolling counter is not checked here (that needs state: :class:`hal.e2e.E2EReceiver`).

    Parameters
    ----------
    frame : Frame
        A received frame.

    Returns
    -------
    Message
        :class:`MotorCommand`, :class:`ImuSample`, :class:`EncoderSample`,
        :class:`MotorStatus` or :class:`Heartbeat`.

    Raises
    ------
    FrameRejected
        With ``reason`` one of :data:`REJECT_REASONS` (never ``*_counter``).
    """
    return decode_checked(frame)[0]


def frame_counter(frame: Frame) -> int:
    """The 4-bit rolling counter of a safety frame (low nibble of byte 1)."""
    return frame.data[1] & _COUNTER_MASK


def message_name(frame: Frame) -> str | None:
    """The DBC message name for a frame's id, or None when it is not in the protocol."""
    entry = _DECODERS.get(frame.arbitration_id & COMMAND_MASK)
    return entry[0].name if entry else None


# ------------------------------------------------------------------ encoders' counts
_ENC_HALF = 1 << (MESSAGES[ENCODERS].signals["left_counts"].length - 1)
_ENC_MOD = 2 * _ENC_HALF


def wrap_counts(counts: int) -> int:
    """Wrap an unbounded count into the 24-bit signed wire range."""
    return (int(counts) + _ENC_HALF) % _ENC_MOD - _ENC_HALF


def unwrap_counts(previous_unwrapped: int, wrapped: int) -> int:
    """Unwrap a wire count with a modular delta from the previous unwrapped count.

    Exact as long as the wheel moves less than 2**23 counts between two frames.

    Parameters
    ----------
    previous_unwrapped : int
        The last unwrapped count, counts.
    wrapped : int
        The newly received (wrapped) count, counts.

    Returns
    -------
    int
        The new unwrapped count, counts.
    """
    delta = (wrapped - previous_unwrapped + _ENC_HALF) % _ENC_MOD - _ENC_HALF
    return previous_unwrapped + delta


class EncoderUnwrapper:
    """Turns wrapped :class:`EncoderSample` counts into continuous counts (first sample taken as is)."""

    def __init__(self) -> None:
        self._left: int | None = None
        self._right: int | None = None

    def __call__(self, sample: EncoderSample) -> EncoderSample:
        if self._left is None or self._right is None:
            self._left, self._right = sample.left_counts, sample.right_counts
        else:
            self._left = unwrap_counts(self._left, sample.left_counts)
            self._right = unwrap_counts(self._right, sample.right_counts)
        return EncoderSample(sample.node_id, self._left, self._right)


def __getattr__(name: str) -> Any:
    """``E2EReceiver`` and ``decode_signals``, re-exported on first use (their modules import this one)."""
    if name == "E2EReceiver":
        from hal.e2e import E2EReceiver

        return E2EReceiver
    if name == "decode_signals":
        from hal.signals import decode_signals

        return decode_signals
    raise AttributeError(f"module {__name__!r} has no attribute {name!r}")


__all__ = [
    "DB", "DBC_PATH", "DB_NODES", "PROTOCOL_VERSION", "NODE_SHIFT", "COMMAND_MASK", "MIN_NODE_ID", "MAX_NODE_ID",
    "MAX_STANDARD_ID", "REJECT_REASONS", "HEARTBEAT_PERIOD_S", "MESSAGES", "MESSAGES_BY_COMMAND",
    "HEARTBEAT_BY_ROLE", "MOTOR_COMMAND", "IMU", "ENCODERS", "MOTOR_STATUS", "FAULT_SIGNALS",
    "crc8_j1850", "e2e_crc", "data_id_bytes", "SignalInfo", "MessageInfo", "message_info", "signal_info",
    "commands_sent_by", "arbitration_id", "split_id", "encode", "encode_motor_command", "encode_imu",
    "encode_encoders", "encode_motor_status", "encode_heartbeat", "decode", "decode_checked", "decode_signals",
    "frame_counter", "message_name", "E2EReceiver",
    "wrap_counts", "unwrap_counts", "EncoderUnwrapper", "FirmwareState", "SensorNodeState",
]
