"""hal.datagram: python-can's udp_multicast datagram without can.Message, checked against python-can.

Golden bytes pin the wire format; python-can's own ``pack_message`` / ``unpack_message`` are the
reference both ways, on fixed cases and on generated ones (hypothesis), so a python-can peer
and a dualbeacon bus understand each other's datagrams exactly.
"""
from __future__ import annotations

import can
import msgpack
import pytest
from can.interfaces.udp_multicast.utils import pack_message, unpack_message
from hypothesis import given, settings
from hypothesis import strategies as st

from hal.datagram import KEYS, MalformedDatagram, decode_datagram, encode_datagram
from hal.frames import Frame

TAG = "239.74.163.2#7.1"
TS = 1765600000.123456789

# MotorCommand of car 1 (tests/test_codec.py's golden payload), as python-can 4.x packs it
GOLDEN_HEX = (
    "8ba974696d657374616d70cb0000000000000000ae6172626974726174696f6e5f696421ae69735f657874656e6465645f"
    "6964c2af69735f72656d6f74655f6672616d65c2ae69735f6572726f725f6672616d65c2a76368616e6e656cb0323339"
    "2e37342e3136332e3223372e31a3646c6308a464617461c4089613a50918fc0000a569735f6664c2ae62697472617465"
    "5f737769746368c2b56572726f725f73746174655f696e64696361746f72c2")


def reference(payload: bytes, channel: str = "rx") -> tuple[Frame | None, object]:
    """What python-can's receive path makes of a datagram, as the Frame our adapter used to build."""
    msg = unpack_message(payload, replace={"timestamp": TS}, check=True)
    if msg.is_fd:
        return None, msg.channel
    return Frame(msg.arbitration_id, bytes(msg.data), msg.timestamp, msg.is_extended_id, msg.is_error_frame,
                 msg.is_remote_frame, msg.dlc, channel), msg.channel


def test_golden_bytes_are_python_cans() -> None:
    frame = Frame(0x021, bytes.fromhex("9613a50918fc0000"))
    ours = encode_datagram(frame, TAG)
    assert ours.hex() == GOLDEN_HEX
    assert ours == pack_message(can.Message(arbitration_id=0x21, data=frame.data, is_extended_id=False, channel=TAG))
    got, tag = decode_datagram(bytes.fromhex(GOLDEN_HEX), TS, "rx")
    assert got == Frame(0x021, frame.data, TS, False, False, False, 8, "rx") and tag == TAG


CASES = [
    can.Message(arbitration_id=0x7FF, data=b"", is_extended_id=False),
    can.Message(arbitration_id=0x123, data=bytes(range(8)), is_extended_id=False, channel="peer"),
    can.Message(arbitration_id=0x1FFFFFFF, data=b"\x01\x02", is_extended_id=True),
    can.Message(arbitration_id=0x040, data=bytes(8), is_extended_id=True, is_error_frame=True),
    can.Message(arbitration_id=0x055, is_remote_frame=True, dlc=4, is_extended_id=False),
    can.Message(arbitration_id=0x10, data=bytes(12), is_fd=True, bitrate_switch=True, is_extended_id=False),
]


@pytest.mark.parametrize("msg", CASES, ids=lambda m: f"{m.arbitration_id:x}")
def test_decodes_what_python_can_sends_as_python_can_does(msg: can.Message) -> None:
    payload = pack_message(msg)
    assert decode_datagram(payload, TS, "rx") == reference(payload)


@pytest.mark.parametrize("frame", [
    Frame(0x000, b""), Frame(0x7FF, bytes(range(8))), Frame(0x055, b"", is_remote_frame=True, dlc=3),
    Frame(0x1ABCDEF, b"\xff", is_extended_id=True), Frame(0x040, bytes(8), is_error_frame=True, is_extended_id=True),
], ids=str)
def test_python_can_reads_what_we_send(frame: Frame) -> None:
    msg = unpack_message(encode_datagram(frame, TAG), check=True)
    assert (msg.arbitration_id, bytes(msg.data), msg.is_extended_id, msg.is_remote_frame, msg.is_error_frame,
            msg.dlc, msg.channel, msg.is_fd) == (frame.arbitration_id, frame.data, frame.is_extended_id,
                                                 frame.is_remote_frame, frame.is_error_frame, frame.length, TAG, False)


def test_a_remote_frame_loses_its_data_as_in_can_message() -> None:
    payload = msgpack.packb({"arbitration_id": 0x21, "is_extended_id": False, "is_remote_frame": True,
                             "data": b"xyz", "dlc": 2}, use_bin_type=True)
    assert decode_datagram(payload, TS, "rx") == reference(payload) == (
        Frame(0x21, b"", TS, False, False, True, 2, "rx"), None)


def test_an_fd_frame_is_dropped_not_malformed() -> None:
    payload = pack_message(CASES[-1])
    assert decode_datagram(payload, TS, "rx") == (None, None)


@pytest.mark.parametrize("payload, why", [
    (b"", "cannot unpack"),
    (b"\xc1", "cannot unpack"),
    (msgpack.packb(42), "not a msgpack map"),
    (msgpack.packb([1, 2]), "not a msgpack map"),
    (msgpack.packb({"arbitration_id": 1, "colour": "red"}), "unknown field"),
    (msgpack.packb({1: 2}), "map key"),
    (msgpack.packb({"arbitration_id": 0x800, "is_extended_id": False, "data": b""}), "out of range"),
    (msgpack.packb({"arbitration_id": -1, "data": b""}), "out of range"),
    (msgpack.packb({"arbitration_id": "0x21", "data": b""}), "out of range"),
    (msgpack.packb({"arbitration_id": 1, "dlc": 9, "data": bytes(9)}), "dlc 9"),
    (msgpack.packb({"arbitration_id": 1, "dlc": 4, "data": bytes(8)}, use_bin_type=True), "dlc 4 but 8"),
    (msgpack.packb({"arbitration_id": 1, "is_remote_frame": True, "is_error_frame": True}), "remote"),
    (msgpack.packb({"arbitration_id": 1, "data": 3.5}), "data is float"),
    (msgpack.packb({"arbitration_id": 1, "data": [1, 256]}), "data is list"),
    (msgpack.packb({"arbitration_id": 1, "data": b"", "bitrate_switch": True}, use_bin_type=True), "FD flags"),
    (msgpack.packb({"arbitration_id": 1, "data": b"" * 2, "timestamp": 1.0})[:-1], "cannot unpack"),
])
def test_garbage_is_malformed_and_says_why(payload: bytes, why: str) -> None:
    with pytest.raises(MalformedDatagram, match=why):
        decode_datagram(payload, TS, "rx")


FIELDS = {
    "timestamp": st.floats(0, 2e9),
    "arbitration_id": st.one_of(st.integers(-2, 0x20000001), st.sampled_from([0x7FF, 0x800, 0x1FFFFFFF])),
    "is_extended_id": st.booleans(),
    "is_remote_frame": st.booleans(),
    "is_error_frame": st.booleans(),
    "channel": st.one_of(st.none(), st.text(max_size=20)),
    "dlc": st.one_of(st.none(), st.integers(-1, 65)),
    "data": st.one_of(st.none(), st.binary(max_size=65), st.lists(st.integers(0, 255), max_size=9)),
    "is_fd": st.booleans(),
    "bitrate_switch": st.booleans(),
    "error_state_indicator": st.booleans(),
}


@settings(max_examples=400, deadline=None)
@given(st.fixed_dictionaries({}, optional=FIELDS))
def test_accepts_and_refuses_exactly_what_python_can_does(fields: dict) -> None:
    """Any subset of the fields with any plausible values: python-can's receive path and ours agree on
    whether it is a frame and, if so, on every field of it."""
    payload = msgpack.packb(fields, use_bin_type=True)
    try:
        want = reference(payload)
    except (TypeError, ValueError):
        with pytest.raises(MalformedDatagram):
            decode_datagram(payload, TS, "rx")
        return
    assert decode_datagram(payload, TS, "rx") == want


def test_keys_are_python_cans() -> None:
    assert tuple(msgpack.unpackb(pack_message(can.Message()), raw=False)) == KEYS


def test_a_plain_python_can_peer_and_our_bus_hear_each_other(private_netns) -> None:
    """On a real udp_multicast socket pair: python-can's own bus sends to the channel group, which our
    bus joins; our bus sends extended-id frames there too (standard ids go to their own groups)."""
    import os
    import time

    from hal.bus import CanConfig, open_bus

    cfg = CanConfig("udp_multicast", "239.74.163.2", options={"port": 44100 + os.getpid() % 1000})
    ours = open_bus(cfg)
    peer = can.Bus(interface="udp_multicast", channel=cfg.channel, receive_own_messages=False, **cfg.options)
    try:
        t0 = time.time()
        peer.send(can.Message(arbitration_id=0x123, data=b"\x01\x02\x03", is_extended_id=False))
        peer.send(can.Message(arbitration_id=0x1ABCDEF, data=b"", is_extended_id=True))
        got = [ours.recv(2.0), ours.recv(2.0)]
        assert [(f.arbitration_id, f.data, f.is_extended_id, f.dlc) for f in got] == [
            (0x123, b"\x01\x02\x03", False, 3), (0x1ABCDEF, b"", True, 0)]
        assert all(t0 - 0.01 <= f.timestamp_s <= time.time() for f in got)   # the kernel's receive time
        assert ours.health().rx_malformed == 0
        ours.send(Frame(0x1F00001, b"\xaa\xbb", is_extended_id=True))
        heard = []
        while (msg := peer.recv(0.5)) is not None:   # python-can's socket also hears its own two
            heard.append((msg.arbitration_id, bytes(msg.data), msg.is_extended_id))
        assert (0x1F00001, b"\xaa\xbb", True) in heard, heard
    finally:
        ours.close()
        peer.shutdown()
