"""python-can's ``udp_multicast`` datagram, encoded and decoded without ``can.Message``.

python-can's ``udp_multicast`` bus sends each frame as one UDP datagram holding a msgpack map of
the ``can.Message`` fields (``can.interfaces.udp_multicast.utils.pack_message``); a receiver
replaces the timestamp with the kernel's receive time. :class:`hal.bus.UdpMulticastBus` reads
and writes its socket with these two pure functions instead of python-can's receive path
(``select``, ``recvmsg``, ``unpack_message``, ``can.Message(check=True)``, ``BusABC.recv``, then
our conversion to :class:`Frame`). The datagram is the same, so any python-can
``udp_multicast`` peer interoperates (``tests/test_datagram.py`` checks both directions against
python-can's own functions).

Why: python-can's per-frame layers cost more than the frame. On the 2-core development VM a queued
frame's ``CanBus.recv`` took 6.4 us this way against 10.9 us, and a frame that wakes a waiting
process ~57 us of CPU per round trip and side against ~71 us for bare python-can
(``bench/bench_hal.py``, the ping-pong figures). A lockstep SITL step receives about 20 frames
across its processes.

The checks are python-can's (``can.Message(check=True)``): id range, DLC against the data, no
FD-only flags on a classic frame; a remote frame's data is dropped, as ``can.Message`` drops it. An FD frame is dropped, as python-can's
classic bus drops it. Anything else that is no frame raises :class:`MalformedDatagram`.
"""
from __future__ import annotations

import msgpack

from hal.frames import MAX_ARBITRATION_ID, MAX_CLASSIC_DATA, Frame

#: The map keys python-can writes (``pack_message``), in its order; a datagram may leave some out
#: (``can.Message`` defaults them) but may hold no other.
KEYS = ("timestamp", "arbitration_id", "is_extended_id", "is_remote_frame", "is_error_frame",
        "channel", "dlc", "data", "is_fd", "bitrate_switch", "error_state_indicator")
_KEYSET = frozenset(KEYS)


class MalformedDatagram(ValueError):
    """A datagram that is no python-can frame (the message says why)."""


def encode_datagram(frame: Frame, sender_tag: str | None) -> bytes:
    """The datagram python-can's ``pack_message`` makes of this frame.

    Parameters
    ----------
    frame : Frame
        A classic frame; its ``timestamp_s`` and ``channel`` are not sent (the timestamp is sent
        as 0.0, as python-can sends a new message's).
    sender_tag : str or None
        Sent in the ``channel`` field: the sending bus's tag, by which a receiver on the same
        socket group recognises its own frames.

    Returns
    -------
    bytes
        The msgpack map (binary ``data``, as ``use_bin_type=True``).
    """
    data = bytes(frame.data)
    return msgpack.packb({
        "timestamp": 0.0, "arbitration_id": frame.arbitration_id, "is_extended_id": frame.is_extended_id,
        "is_remote_frame": frame.is_remote_frame, "is_error_frame": frame.is_error_frame,
        "channel": sender_tag, "dlc": frame.length, "data": data, "is_fd": False,
        "bitrate_switch": False, "error_state_indicator": False}, use_bin_type=True)


def decode_datagram(payload: bytes, timestamp_s: float, channel: str) -> tuple[Frame | None, object]:
    """The frame in one datagram, and its sender's tag.

    Parameters
    ----------
    payload : bytes
        The datagram.
    timestamp_s : float
        Its kernel receive time, epoch s (becomes ``Frame.timestamp_s``).
    channel : str
        The receiving bus's channel (becomes ``Frame.channel``).

    Returns
    -------
    (Frame or None, object)
        The frame (None for a CAN FD frame, which a classic bus ignores) and the datagram's
        ``channel`` field (the sender's tag; None when absent).

    Raises
    ------
    MalformedDatagram
        Not msgpack, not a map, an unknown key, or a field python-can would refuse.
    """
    try:
        d = msgpack.unpackb(payload, raw=False)
    except Exception as exc:  # msgpack raises ExtraData, FormatError, StackError, ValueError, ...
        raise MalformedDatagram(f"cannot unpack ({type(exc).__name__}: {exc})") from None
    if type(d) is not dict:
        raise MalformedDatagram(f"not a msgpack map but {type(d).__name__}")
    if not _KEYSET.issuperset(d):
        raise MalformedDatagram(f"unknown field(s) {sorted(map(str, d.keys() - _KEYSET))}")
    rtr = bool(d.get("is_remote_frame", False))
    data = d.get("data")
    if data is None or rtr:   # a remote frame carries no data: can.Message drops what came
        data = b""
    elif type(data) is not bytes:
        try:
            data = bytes(data) if isinstance(data, (bytearray, list, tuple)) else None
        except (TypeError, ValueError):
            data = None
        if data is None:
            raise MalformedDatagram(f"data is {type(d['data']).__name__}, not bytes")
    arb = d.get("arbitration_id", 0)
    ext = bool(d.get("is_extended_id", True))
    err = bool(d.get("is_error_frame", False))
    fd = bool(d.get("is_fd", False))
    dlc = d.get("dlc")
    if dlc is None:
        dlc = len(data)
    if type(arb) is not int or not 0 <= arb <= MAX_ARBITRATION_ID[ext]:
        raise MalformedDatagram(f"arbitration id {arb!r} out of range for a {'29' if ext else '11'}-bit id")
    if type(dlc) is not int or not 0 <= dlc <= (64 if fd else MAX_CLASSIC_DATA):
        raise MalformedDatagram(f"dlc {dlc!r} out of range")
    if rtr and (err or fd):
        raise MalformedDatagram("a remote frame that is also an error or FD frame")
    if not rtr and dlc != len(data):
        raise MalformedDatagram(f"dlc {dlc} but {len(data)} data bytes")
    if not fd and (d.get("bitrate_switch") or d.get("error_state_indicator")):
        raise MalformedDatagram("FD flags on a classic frame")
    tag = d.get("channel")
    if fd:
        return None, tag
    return Frame(arb, data, timestamp_s, ext, err, rtr, dlc, channel), tag
