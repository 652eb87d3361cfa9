"""Pure codecs for the dualbeacon CAN protocol (``hal/protocol.dbc``).

Everything about the wire layout (frame lengths, bit positions, scales,
ranges, command numbers, enum values) comes from the DBC, loaded once with
cantools at import. For speed the per-signal data is compiled into small
tuples and frames are packed with integer shifts; ``tests/test_codec.py``
proves bit-for-bit equality with ``cantools`` ``encode_message`` /
``decode_message``.

Identifiers
    ``arbitration_id = node_id << 5 | command``, 11-bit, ``node_id`` 1..63.
    The DBC lists every message at node 0 (frame id == command number).

Encoding rules
    * Out-of-range physical values are **clipped** to the DBC signal's
      ``[minimum, maximum]`` before scaling, then rounded half-to-even as
      cantools does (``round((value - offset) / scale)``).
    * Wrapping signals (DBC signal attribute ``Wrapping = 1``: the encoder
      counts) are wrapped modulo ``2**length`` into the signed range instead.
    * NaN is rejected with :class:`base.errors.ProtocolError`.

End-to-end protection (safety frames: the messages with ``crc`` and ``counter`` signals)
    AUTOSAR E2E profile 1 layout: CRC in byte 0, 4-bit rolling counter in the
    low nibble of byte 1. The CRC is CRC-8 SAE J1850 (poly 0x1D, init 0xFF,
    xor-out 0xFF; check value 0x4B for ``b"123456789"``) over the data id,
    then bytes 1..7. The data id is the 11-bit arbitration id as two bytes,
    low byte first, then high byte (as profile 1's ``DATAID_BOTH`` mode).
    Because the id is in the CRC, a frame whose id bits are corrupted into
    another valid id fails the CRC.
"""
from __future__ import annotations

import math
import pathlib
from dataclasses import dataclass
from typing import Any, Callable

import cantools

from hal.frames import (
    MAX_ARBITRATION_ID,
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
from base.errors import FrameRejected, ProtocolError

DBC_PATH = pathlib.Path(__file__).resolve().with_name("protocol.dbc")
NODE_SHIFT = 5
COMMAND_MASK = (1 << NODE_SHIFT) - 1
MAX_STANDARD_ID = MAX_ARBITRATION_ID[False]   # the protocol uses 11-bit ids
MIN_NODE_ID = 1
MAX_NODE_ID = MAX_STANDARD_ID >> NODE_SHIFT  # 63

DB = cantools.database.load_file(str(DBC_PATH), frame_id_mask=COMMAND_MASK)
"""The cantools database (``frame_id_mask=0x1F``: any node's frame finds its message)."""

PROTOCOL_VERSION = int(DB.version)
"""The DBC ``VERSION``, sent in every heartbeat."""

# Message names in the DBC (the only names the code refers to).
MOTOR_COMMAND = "MotorCommand"
IMU = "Imu"
ENCODERS = "Encoders"
MOTOR_STATUS = "MotorStatus"
HEARTBEAT_BY_ROLE: dict[NodeRole, str] = {
    NodeRole.FIRMWARE: "HeartbeatFirmware",
    NodeRole.MOTOR_DRIVER: "HeartbeatDriver",
    NodeRole.IMU: "HeartbeatImu",
    NodeRole.ENCODERS: "HeartbeatEncoders",
}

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
"""Every reason :func:`decode` or :class:`E2EReceiver` can reject a frame for."""


# --------------------------------------------------------------------------- CRC
def _make_crc_table(poly: int) -> tuple[int, ...]:
    table = []
    for byte in range(256):
        crc = byte
        for _ in range(8):
            crc = ((crc << 1) ^ poly) & 0xFF if crc & 0x80 else (crc << 1) & 0xFF
        table.append(crc)
    return tuple(table)


CRC8_POLY = 0x1D
CRC8_INIT = 0xFF
CRC8_XOR_OUT = 0xFF
_CRC_TABLE = _make_crc_table(CRC8_POLY)


def crc8_j1850(data: bytes, init: int = CRC8_INIT, xor_out: int = CRC8_XOR_OUT) -> int:
    """CRC-8 SAE J1850 (poly 0x1D, no reflection).

    Parameters
    ----------
    data : bytes
        The bytes to protect.
    init, xor_out : int
        Start value and final xor (0xFF, 0xFF for SAE J1850).

    Returns
    -------
    int
        The CRC, 0..255 (0x4B for ``b"123456789"``).
    """
    crc = init
    table = _CRC_TABLE
    for b in data:
        crc = table[crc ^ b]
    return crc ^ xor_out


def data_id_bytes(arbitration_id: int) -> bytes:
    """The data id the E2E CRC covers first: the arbitration id, low byte then high byte."""
    return bytes((arbitration_id & 0xFF, (arbitration_id >> 8) & 0xFF))


_CRC_PREFIX: dict[int, int] = {}


def _crc_prefix(arbitration_id: int) -> int:
    state = _CRC_PREFIX.get(arbitration_id)
    if state is None:
        state = CRC8_INIT
        for b in data_id_bytes(arbitration_id):
            state = _CRC_TABLE[state ^ b]
        _CRC_PREFIX[arbitration_id] = state
    return state


def e2e_crc(arbitration_id: int, data: bytes) -> int:
    """The E2E CRC of a safety frame: CRC-8 J1850 over the data id, then ``data[1:]``.

    Parameters
    ----------
    arbitration_id : int
        The frame's 11-bit id (the data id).
    data : bytes
        The full payload; byte 0 (the CRC itself) is skipped.

    Returns
    -------
    int
        The CRC that belongs in byte 0.
    """
    crc = _crc_prefix(arbitration_id)
    table = _CRC_TABLE
    for b in data[1:]:
        crc = table[crc ^ b]
    return crc ^ CRC8_XOR_OUT


# ----------------------------------------------------------- compiled DBC layout
@dataclass(frozen=True, slots=True)
class SignalInfo:
    """One DBC signal, compiled for fast packing (little-endian only).

    Attributes
    ----------
    name : str
    start, length : int
        Bit position (Intel numbering) and width, bits.
    signed : bool
    scale, offset : float
        ``physical = raw * scale + offset``.
    minimum, maximum : float
        The DBC physical range; encode clips to it.
    identity : bool
        scale 1 and offset 0: decoded values are ints (cantools' IdentityConversion).
    wrap : bool
        DBC attribute ``Wrapping``: encode wraps modulo ``2**length`` instead of clipping.
    """

    name: str
    start: int
    length: int
    signed: bool
    scale: float
    offset: float
    minimum: float
    maximum: float
    identity: bool
    wrap: bool

    @property
    def mask(self) -> int:
        return (1 << self.length) - 1

    @property
    def raw_min(self) -> int:
        return -(1 << (self.length - 1)) if self.signed else 0

    @property
    def raw_max(self) -> int:
        return (1 << (self.length - 1)) - 1 if self.signed else (1 << self.length) - 1


@dataclass(frozen=True, slots=True)
class MessageInfo:
    """One DBC message, compiled.

    Attributes
    ----------
    name : str
    command : int
        Low 5 bits of the arbitration id (the DBC frame id).
    length : int
        Payload length, bytes (the only accepted length).
    safety : bool
        Carries ``crc`` (byte 0) and ``counter`` (byte 1 low nibble).
    signals : dict[str, SignalInfo]
        Every signal by name.
    cycle_time_s : float or None
        DBC ``GenMsgCycleTime``, s.
    senders : tuple of str
        The DBC nodes (``BU_``) that send it: ``Firmware``, ``MotorDriver``, ``ImuNode``, ``EncoderNode``.
    """

    name: str
    command: int
    length: int
    safety: bool
    signals: dict[str, SignalInfo]
    cycle_time_s: float | None
    senders: tuple[str, ...] = ()

    def arbitration_id(self, node_id: int) -> int:
        """``node_id << 5 | command``; raises ProtocolError for a node id outside 1..63."""
        if not (isinstance(node_id, int) and MIN_NODE_ID <= node_id <= MAX_NODE_ID):
            raise ProtocolError(f"{self.name}: node_id must be an int in {MIN_NODE_ID}..{MAX_NODE_ID}, got {node_id!r}")
        return node_id << NODE_SHIFT | self.command


def _compile_signal(sig: Any) -> SignalInfo:
    if sig.byte_order != "little_endian":
        raise ProtocolError(f"signal {sig.name}: only little-endian signals are supported")
    if sig.is_float or sig.is_multiplexer or sig.multiplexer_ids:
        raise ProtocolError(f"signal {sig.name}: float and multiplexed signals are not supported")
    attrs = sig.dbc.attributes if sig.dbc is not None else {}
    wrap = bool(attrs["Wrapping"].value) if "Wrapping" in attrs else False
    conv = sig.conversion
    info = SignalInfo(
        name=sig.name, start=sig.start, length=sig.length, signed=sig.is_signed,
        scale=conv.scale, offset=conv.offset,
        minimum=sig.minimum if sig.minimum is not None else None,  # type: ignore[arg-type]
        maximum=sig.maximum if sig.maximum is not None else None,  # type: ignore[arg-type]
        identity=(conv.scale == 1 and conv.offset == 0), wrap=wrap,
    )
    if info.minimum is None or info.maximum is None:
        raise ProtocolError(f"signal {sig.name}: the DBC must give a [min|max] range")
    # The clip range must map inside the raw range, so a clipped value always fits.
    lo = round((info.minimum - info.offset) / info.scale)
    hi = round((info.maximum - info.offset) / info.scale)
    if lo < info.raw_min or hi > info.raw_max:
        raise ProtocolError(f"signal {sig.name}: [min|max] does not fit in {info.length} bits")
    return info


def _compile() -> tuple[dict[str, MessageInfo], dict[int, MessageInfo]]:
    by_name: dict[str, MessageInfo] = {}
    by_command: dict[int, MessageInfo] = {}
    for m in DB.messages:
        if m.is_extended_frame or m.frame_id > COMMAND_MASK:
            raise ProtocolError(f"{m.name}: DBC frame id must be the 5-bit command number (node 0)")
        sigs = {s.name: _compile_signal(s) for s in m.signals}
        safety = "crc" in sigs and "counter" in sigs
        if safety:
            crc, ctr = sigs["crc"], sigs["counter"]
            if (crc.start, crc.length, ctr.start, ctr.length, m.length) != (0, 8, 8, 4, 8):
                raise ProtocolError(f"{m.name}: E2E profile 1 needs crc at bit 0 (8), counter at bit 8 (4), 8 bytes")
        cycle = m.cycle_time / 1000.0 if m.cycle_time else None
        info = MessageInfo(m.name, m.frame_id, m.length, safety, sigs, cycle, tuple(m.senders))
        by_name[m.name] = info
        by_command[m.frame_id] = info
    return by_name, by_command


MESSAGES, MESSAGES_BY_COMMAND = _compile()
"""Compiled messages by DBC name and by command number."""
DB_NODES: tuple[str, ...] = tuple(n.name for n in DB.nodes)
"""The DBC's nodes (``BU_``), one set per car."""


def _check_enums() -> None:
    def choices(msg: str) -> dict[int, str]:
        sig = DB.get_message_by_name(msg).get_signal_by_name("state")
        return {int(k): str(v) for k, v in (sig.choices or {}).items()}

    pairs: list[tuple[str, type]] = [(MOTOR_STATUS, DriverState)]
    for role, name in HEARTBEAT_BY_ROLE.items():
        pairs.append((name, STATE_ENUM_BY_ROLE[role]))
    for msg, enum_cls in pairs:
        want = {int(e): e.name for e in enum_cls}
        if choices(msg) != want:
            raise ProtocolError(f"{msg}.state VAL_ table {choices(msg)} != {enum_cls.__name__} {want}")
    status = MESSAGES[MOTOR_STATUS].signals
    base = min(s.start for n, s in status.items() if n.startswith("fault_"))
    for flag in FaultFlags:
        if flag is FaultFlags.NONE:
            continue
        sig = status.get(f"fault_{flag.name.lower()}")
        if sig is None or sig.length != 1 or 1 << (sig.start - base) != int(flag):
            raise ProtocolError(f"FaultFlags.{flag.name} does not match DBC signal fault_{flag.name.lower()}")


_check_enums()
_FAULT_SIGNALS: tuple[tuple[str, FaultFlags], ...] = tuple(
    (f"fault_{f.name.lower()}", f) for f in FaultFlags if f is not FaultFlags.NONE
)


_hb_cycles = {MESSAGES[n].cycle_time_s for n in HEARTBEAT_BY_ROLE.values()}
if len(_hb_cycles) != 1 or None in _hb_cycles:
    raise ProtocolError(f"every heartbeat needs the same GenMsgCycleTime in the DBC, got {_hb_cycles}")
HEARTBEAT_PERIOD_S: float = _hb_cycles.pop()  # type: ignore[assignment]
"""Heartbeat period, s (the DBC's ``GenMsgCycleTime`` of the heartbeats: 0.1 s, i.e. 10 Hz)."""


def commands_sent_by(*dbc_nodes: str) -> frozenset[int]:
    """Command numbers of the messages any of these DBC nodes sends (e.g. ``"Firmware"``)."""
    unknown = set(dbc_nodes) - set(DB_NODES)
    if unknown:
        raise ProtocolError(f"no DBC node {sorted(unknown)[0]!r}; the DBC has {', '.join(DB_NODES)}")
    return frozenset(m.command for m in MESSAGES.values() if set(m.senders) & set(dbc_nodes))


def message_info(name: str) -> MessageInfo:
    """The compiled DBC message called ``name`` (e.g. ``"Imu"``)."""
    return MESSAGES[name]


def signal_info(message: str, signal: str) -> SignalInfo:
    """The compiled DBC signal ``signal`` of ``message``."""
    return MESSAGES[message].signals[signal]


def arbitration_id(message: str, node_id: int) -> int:
    """The arbitration id of ``message`` sent by/for car ``node_id``."""
    return MESSAGES[message].arbitration_id(node_id)


def split_id(arbitration_id: int) -> tuple[int, int]:
    """``(node_id, command)`` of an arbitration id."""
    return arbitration_id >> NODE_SHIFT, arbitration_id & COMMAND_MASK


# ------------------------------------------------------------------- packing
# Each message's signals are compiled into a generated Python function (straight-line code,
# constants bound by name) so that packing costs about as much as hand-written shifts.
# The arithmetic is cantools' own: clip to [minimum, maximum], raw = round((v - offset) / scale)
# (round half to even), physical = raw * scale + offset; identity signals round(v) and decode to int;
# wrapping signals keep raw & mask, which is the two's-complement wrap modulo 2**length.


def _clip(v: Any, lo: float, hi: float, what: str) -> Any:
    """Slow path of a generated packer: a value outside [lo, hi], or NaN."""
    if v != v:
        raise ProtocolError(f"{what}: NaN cannot be encoded")
    return lo if v < lo else hi


def _gen_pack(msg: str, names: tuple[str, ...]) -> Callable[..., int]:
    ns: dict[str, Any] = {"ProtocolError": ProtocolError, "clip": _clip, "INF": math.inf}
    args = ", ".join(f"v{i}" for i in range(len(names)))
    lines = [f"def pack({args}):"]
    terms = []
    for i, n in enumerate(names):
        sig = MESSAGES[msg].signals[n]
        ns[f"LO{i}"], ns[f"HI{i}"], ns[f"SC{i}"], ns[f"OF{i}"] = sig.minimum, sig.maximum, sig.scale, sig.offset
        if sig.wrap:
            lines.append(f"    if v{i} != v{i} or v{i} in (INF, -INF):")
            lines.append(f"        raise ProtocolError('{msg}.{n}: NaN or infinity cannot be wrapped')")
            raw = f"round(v{i})"
        else:
            # NaN fails the range test too, so the fast path is one chained comparison.
            lines.append(f"    if not (LO{i} <= v{i} <= HI{i}):\n        v{i} = clip(v{i}, LO{i}, HI{i}, '{msg}.{n}')")
            if sig.identity:
                raw = f"round(v{i})"
            elif sig.offset == 0:  # v - 0 == v exactly, so this is cantools' (v - offset) / scale
                raw = f"round(v{i} / SC{i})"
            else:
                raw = f"round((v{i} - OF{i}) / SC{i})"
        terms.append(f"(({raw}) & {sig.mask}) << {sig.start}")
    lines.append("    return " + " | ".join(terms))
    exec("\n".join(lines), ns)  # noqa: S102 - source built above from the DBC only
    return ns["pack"]


def _gen_unpack(msg: str, names: tuple[str, ...]) -> Callable[[int], tuple]:
    ns: dict[str, Any] = {}
    lines = ["def unpack(w):"]
    outs = []
    for i, n in enumerate(names):
        sig = MESSAGES[msg].signals[n]
        ns[f"SC{i}"], ns[f"OF{i}"] = sig.scale, sig.offset
        lines.append(f"    r{i} = (w >> {sig.start}) & {sig.mask}")
        if sig.signed:
            lines.append(f"    if r{i} >= {1 << (sig.length - 1)}:\n        r{i} -= {1 << sig.length}")
        outs.append(f"r{i}" if sig.identity else f"r{i} * SC{i} + OF{i}")  # + 0 kept: -0.0 + 0 -> 0.0
    lines.append("    return (" + ", ".join(outs) + ",)")
    exec("\n".join(lines), ns)  # noqa: S102
    return ns["unpack"]


def _pack(packers: Callable[..., int], values: tuple, msg: str) -> int:
    """Pack physical ``values`` (in the message's signal order) into the payload integer."""
    return packers(*values)


_CMD_SIGS = ("torque_left_nm", "torque_right_nm", "enable")
_IMU_SIGS = ("gyro_pitch_rad_s", "gyro_yaw_rad_s", "accel_x_m_s2", "accel_z_m_s2")
_ENC_SIGS = ("left_counts", "right_counts")
_STATUS_SIGS = ("state", *(n for n, _ in _FAULT_SIGNALS), "torque_left_measured_nm",
                "torque_right_measured_nm", "bus_voltage_v")
_HB_SIGS = ("state", "protocol_version", "uptime_ms")
_SIGS = {MOTOR_COMMAND: _CMD_SIGS, IMU: _IMU_SIGS, ENCODERS: _ENC_SIGS, MOTOR_STATUS: _STATUS_SIGS,
         **{n: _HB_SIGS for n in HEARTBEAT_BY_ROLE.values()}}
_PACK = {name: _gen_pack(name, sigs) for name, sigs in _SIGS.items()}
_UNPACK = {name: _gen_unpack(name, sigs) for name, sigs in _SIGS.items()}
_COUNTER_SHIFT = MESSAGES[MOTOR_COMMAND].signals["counter"].start
_COUNTER_MASK = MESSAGES[MOTOR_COMMAND].signals["counter"].mask

# node id -> (arbitration id, CRC state after the data id), per message.
_IDS: dict[str, dict[int, tuple[int, int]]] = {
    name: {n: (n << NODE_SHIFT | info.command, _crc_prefix(n << NODE_SHIFT | info.command))
           for n in range(MIN_NODE_ID, MAX_NODE_ID + 1)}
    for name, info in MESSAGES.items()
}


def _crc_tail(c: int, d: bytes, t: tuple[int, ...] = _CRC_TABLE) -> int:
    """Finish the E2E CRC from state ``c`` over ``d[1:8]`` (unrolled)."""
    c = t[c ^ d[1]]
    c = t[c ^ d[2]]
    c = t[c ^ d[3]]
    c = t[c ^ d[4]]
    c = t[c ^ d[5]]
    c = t[c ^ d[6]]
    c = t[c ^ d[7]]
    return c ^ CRC8_XOR_OUT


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
        return Frame(arb, bytes((_crc_tail(prefix, data),)) + data[1:])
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
    return Frame(arb, bytes((_crc_tail(prefix, data),)) + data[1:])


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
    return Frame(arb, bytes((_crc_tail(prefix, data),)) + data[1:])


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
    return Frame(arb, bytes((_crc_tail(prefix, data),)) + data[1:])


def encode_motor_status(status: MotorStatus) -> Frame:
    """Encode a :class:`MotorStatus` (no CRC/counter: not a safety frame).

    Raises
    ------
    ProtocolError
        NaN value or bad node id.
    """
    flags = int(status.fault_flags)
    values = (int(status.state), *(1 if flags & int(f) else 0 for _, f in _FAULT_SIGNALS),
              status.torque_left_measured_nm, status.torque_right_measured_nm, status.bus_voltage_v)
    return _finish(_ST, status.node_id, _pack(_PACK[MOTOR_STATUS], values, MOTOR_STATUS), None)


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
    word = _pack(_PACK[name], (int(hb.state), PROTOCOL_VERSION, int(hb.uptime_ms) & 0xFFFFFFFF), name)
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
    nf = len(_FAULT_SIGNALS)
    for (_, f), bit in zip(_FAULT_SIGNALS, v[1:1 + nf]):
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
_CRC_PREFIX.update({arb: p for ids in _IDS.values() for arb, p in ids.values()})


def _decode(frame: Frame) -> tuple[Message, MessageInfo, int]:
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
        if data[0] != _crc_tail(_CRC_PREFIX[arb], data):
            raise FrameRejected("bad_crc", f"{info.name} id 0x{arb:x}")
        counter = data[1] & 15
    return build(node, int.from_bytes(data, "little")), info, counter


def decode(frame: Frame) -> Message:
    """Decode one frame into its typed message, checking id, flags, length and CRC.

    The rolling counter is not checked here (that needs state: :class:`E2EReceiver`).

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
    return _decode(frame)[0]


# ------------------------------------------------------------- signal dicts
# What a logger wants from a frame: every DBC signal by name, with cantools' own values. The function
# per message is generated from the cantools message (signal order, bit layout, conversion), so the
# dict is the one ``DB.decode_message(..., decode_choices=False)`` returns, key order and int/float
# types included (tests/test_codec.py checks it on golden and random frames).


def _gen_signal_dict(m: Any) -> Callable[[int], dict[str, Any]]:
    conv_factory = cantools.database.conversion.BaseConversion.factory
    identity = cantools.database.conversion.IdentityConversion
    ns: dict[str, Any] = {}
    lines = ["def signal_dict(w):"]
    items = []
    for i, s in enumerate(m.signals):
        sig = MESSAGES[m.name].signals[s.name]  # compiled: little-endian, integer, not multiplexed
        lines.append(f"    r{i} = (w >> {sig.start}) & {sig.mask}")
        if sig.signed:
            lines.append(f"    if r{i} >= {1 << (sig.length - 1)}:\n        r{i} -= {1 << sig.length}")
        # decode_choices=False: a signal with a VAL_ table decodes through its numeric conversion
        c = s.conversion
        conv = conv_factory(scale=c.scale, offset=c.offset, choices=None, is_float=c.is_float)
        if isinstance(conv, identity):
            items.append(f"{s.name!r}: r{i}")
        else:  # cantools' raw_to_scaled: raw * scale + offset, with its scale and offset objects
            ns[f"SC{i}"], ns[f"OF{i}"] = conv.scale, conv.offset
            items.append(f"{s.name!r}: r{i} * SC{i} + OF{i}")
    lines.append("    return {" + ", ".join(items) + "}")
    exec("\n".join(lines), ns)  # noqa: S102 - source built above from the DBC only
    return ns["signal_dict"]


def _state_values(m: Any) -> frozenset[int] | None:
    """The DBC VAL_ table of a message's ``state`` signal (checked against the enums by _check_enums)."""
    try:
        choices = m.get_signal_by_name("state").choices
    except KeyError:
        return None
    return frozenset(int(k) for k in choices) if choices else None


# command -> (MessageInfo, length, safety, signal_dict(payload int), valid state values or None)
_SIGNAL_DECODERS: dict[int, tuple[MessageInfo, int, bool, Callable[[int], dict[str, Any]], frozenset[int] | None]] = {
    m.frame_id: (MESSAGES[m.name], MESSAGES[m.name].length, MESSAGES[m.name].safety, _gen_signal_dict(m),
                 _state_values(m))
    for m in DB.messages
}


def decode_signals(frame: Frame) -> tuple[MessageInfo, dict[str, Any]]:
    """Check one frame as :func:`decode` does and return all of its DBC signals by name.

    For a logger: the values are those of cantools'
    ``DB.decode_message(frame_id, data, decode_choices=False)`` (same keys in
    the same order, ints for unscaled signals, floats for scaled ones), which
    costs about a tenth of cantools' decode. A frame :func:`decode` rejects
    is rejected with the same exception (it is raised by :func:`decode`
    itself).

    Parameters
    ----------
    frame : Frame
        A received frame.

    Returns
    -------
    tuple of (MessageInfo, dict)
        The message and ``{signal name: physical value}`` (``crc`` and
        ``counter`` included for safety frames).

    Raises
    ------
    FrameRejected
        As :func:`decode`: id, flags, length, CRC, or a ``state`` outside the
        DBC's VAL_ table (``bad_value``).
    """
    arb = frame.arbitration_id
    data = frame.data
    entry = _SIGNAL_DECODERS.get(arb & COMMAND_MASK)
    if (entry is None or frame.is_error_frame or frame.is_remote_frame or frame.is_extended_id
            or not MIN_NODE_ID <= arb >> NODE_SHIFT <= MAX_NODE_ID or len(data) != entry[1]
            or (frame.dlc is not None and frame.dlc != len(data))
            or (entry[2] and data[0] != _crc_tail(_CRC_PREFIX[arb], data))):
        _decode(frame)  # the reference check raises the FrameRejected with its reason and detail
    info, _length, _safety, signal_dict, states = entry  # type: ignore[misc]
    sig = signal_dict(int.from_bytes(data, "little"))
    if states is not None and sig["state"] not in states:
        _decode(frame)  # bad_value, raised by the reference decoder
    return info, sig


def frame_counter(frame: Frame) -> int:
    """The 4-bit rolling counter of a safety frame (low nibble of byte 1)."""
    return frame.data[1] & _COUNTER_MASK


def message_name(frame: Frame) -> str | None:
    """The DBC message name for a frame's id, or None when it is not in the protocol."""
    entry = _DECODERS.get(frame.arbitration_id & COMMAND_MASK)
    return entry[0].name if entry else None


class E2EReceiver:
    """Stateful end-to-end check of received frames, per arbitration id.

    A frame is accepted when it decodes (id, flags, length, CRC) and, for a
    safety frame, its counter is exactly one more (mod 16) than the last
    accepted or resynchronised counter of that arbitration id (the first frame
    from an id is accepted). Rejected frames are dropped and counted:

    * ``repeated_counter``: same counter as the last one (a stuck sender or a
      replayed frame); the state is not changed.
    * ``skipped_counter``: the counter jumped by more than ``max_delta`` (frames
      were lost); the frame is dropped and the receiver **resynchronises** on
      its counter, so the next in-sequence frame is accepted.

    :meth:`accept` never raises, for any frame contents.

    Parameters
    ----------
    max_delta : int
        Largest accepted counter step (AUTOSAR ``MaxDeltaCounter``); 1 means
        no frame may be lost.

    Attributes
    ----------
    counts : dict[str, int]
        Rejections by reason (every reason of :data:`REJECT_REASONS`, from 0).
    accepted : int
        Frames accepted.
    """

    def __init__(self, max_delta: int = 1) -> None:
        if not 1 <= max_delta <= 14:
            raise ProtocolError(f"max_delta must be 1..14, got {max_delta}")
        self.max_delta = max_delta
        self.counts: dict[str, int] = dict.fromkeys(REJECT_REASONS, 0)
        self.accepted = 0
        self._last: dict[int, int] = {}

    @property
    def rejected(self) -> int:
        """Total rejected frames."""
        return sum(self.counts.values())

    def reset(self, arbitration_id: int | None = None) -> None:
        """Forget the counter state of one id (or all): the next frame is accepted as a first one."""
        if arbitration_id is None:
            self._last.clear()
        else:
            self._last.pop(arbitration_id, None)

    def accept(self, frame: Frame) -> Message | None:
        """Check one frame.

        Parameters
        ----------
        frame : Frame
            A received frame.

        Returns
        -------
        Message or None
            The decoded message, or None when the frame was rejected (and counted).
        """
        try:
            msg, _, counter = _decode(frame)
        except FrameRejected as exc:
            self.counts[exc.reason] = self.counts.get(exc.reason, 0) + 1
            return None
        if counter >= 0:
            arb = frame.arbitration_id
            last = self._last.get(arb)
            if last is not None:
                delta = (counter - last) & 15
                if delta == 0:
                    self.counts["repeated_counter"] += 1
                    return None
                if delta > self.max_delta:
                    self._last[arb] = counter
                    self.counts["skipped_counter"] += 1
                    return None
            self._last[arb] = counter
        self.accepted += 1
        return msg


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


__all__ = [
    "DB", "DBC_PATH", "PROTOCOL_VERSION", "NODE_SHIFT", "COMMAND_MASK", "MIN_NODE_ID", "MAX_NODE_ID",
    "REJECT_REASONS", "HEARTBEAT_PERIOD_S", "MESSAGES", "MESSAGES_BY_COMMAND", "HEARTBEAT_BY_ROLE",
    "MOTOR_COMMAND", "IMU", "ENCODERS", "MOTOR_STATUS",
    "crc8_j1850", "e2e_crc", "data_id_bytes", "SignalInfo", "MessageInfo", "message_info", "signal_info",
    "arbitration_id", "split_id", "encode", "encode_motor_command", "encode_imu", "encode_encoders",
    "encode_motor_status", "encode_heartbeat", "decode", "decode_signals", "frame_counter", "message_name",
    "E2EReceiver",
    "wrap_counts", "unwrap_counts", "EncoderUnwrapper", "FirmwareState", "SensorNodeState",
]
