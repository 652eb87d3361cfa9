"""The dualbeacon CAN protocol as ``hal/protocol.dbc`` defines it, loaded with cantools and compiled once.

Everything about the wire layout (frame lengths, bit positions, scales, ranges, command numbers,
enum values, cycle times, senders) comes from the DBC; this module checks at import that the DBC
fits the rules the codecs rely on (little-endian integer signals with a ``[min|max]`` range that
fits their bits, the E2E profile 1 layout of the safety frames, ``VAL_`` tables equal to the enums
of :mod:`hal.frames`), so a change to one without the other fails loudly.

Identifiers
    ``arbitration_id = node_id << 5 | command``, 11-bit, ``node_id`` 1..63.
    The DBC lists every message at node 0 (frame id == command number).
"""
from __future__ import annotations

import pathlib
from dataclasses import dataclass
from typing import Any

import cantools

from base.errors import ProtocolError
from hal.frames import MAX_ARBITRATION_ID, STATE_ENUM_BY_ROLE, DriverState, FaultFlags, NodeRole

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
FAULT_SIGNALS: tuple[tuple[str, FaultFlags], ...] = tuple(
    (f"fault_{f.name.lower()}", f) for f in FaultFlags if f is not FaultFlags.NONE
)
"""``(MotorStatus signal name, FaultFlags bit)`` of every fault bit, in bit order."""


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
