"""hal.codec, hal.fastpath and hal.quantise: golden vectors, CRC, E2E rejection, fuzz, and equality with cantools."""
from __future__ import annotations

import functools
import math

import numpy as np
import pytest
from hypothesis import HealthCheck, given, settings
from hypothesis import strategies as st

from hal import codec, fastpath, quantise
from hal.frames import (
    DriverState,
    EncoderSample,
    FaultFlags,
    FirmwareState,
    Frame,
    Heartbeat,
    ImuSample,
    MotorCommand,
    MotorStatus,
    NodeRole,
    SensorNodeState,
)
from base.errors import FrameRejected, ProtocolError

# database=None: nothing is written into the checkout (the vcan VM sees it read-only).
FUZZ = settings(max_examples=400, deadline=None, database=None,
                suppress_health_check=[HealthCheck.too_slow])


def crc8_bitwise(data: bytes) -> int:
    """Independent reference: CRC-8 SAE J1850, bit by bit (poly 0x1D, init 0xFF, xor-out 0xFF)."""
    crc = 0xFF
    for b in data:
        crc ^= b
        for _ in range(8):
            crc = ((crc << 1) ^ 0x1D) & 0xFF if crc & 0x80 else (crc << 1) & 0xFF
    return crc ^ 0xFF


# (name, message, counter, arbitration id, payload hex). Derived once, reviewed by hand
# (see test_golden_motor_command_by_hand / test_golden_imu_bits_by_hand), then frozen.
GOLDEN = [
    ("motor_command", MotorCommand(1, 1.2345, -0.5, True), 3, 0x021, "9613a50918fc0000"),
    ("motor_command_zero", MotorCommand(63, 0.0, 0.0, False), 15, 0x7E1, "710f000000000000"),
    ("imu", ImuSample(5, 0.1, -0.2, 9.81, -1.0), 15, 0x0A2, "932f0338bfeac1f9"),
    ("encoders_wrap", EncoderSample(63, 2**23 + 5, -7), 0, 0x7E3, "1f00050080f9ffff"),
    ("encoders", EncoderSample(2, 123456, -654321), 7, 0x043, "db0740e2010f04f6"),
    ("motor_status", MotorStatus(2, DriverState.WATCHDOG_TRIPPED, FaultFlags.WATCHDOG | FaultFlags.ENCODER,
                                 0.1, 0.2, 24.0), None, 0x044, "0221c80090016009"),
    ("hb_firmware", Heartbeat(1, NodeRole.FIRMWARE, FirmwareState.BALANCING, 1000), None, 0x03C, "0101e8030000"),
    ("hb_driver", Heartbeat(3, NodeRole.MOTOR_DRIVER, DriverState.ARMED, 0xDEADBEEF), None, 0x07D, "0101efbeadde"),
    ("hb_imu", Heartbeat(2, NodeRole.IMU, SensorNodeState.OK, 123456), None, 0x05E, "010140e20100"),
    ("hb_encoders", Heartbeat(4, NodeRole.ENCODERS, SensorNodeState.FAULT, 7), None, 0x09F, "020107000000"),
]


def test_crc_check_value() -> None:
    assert codec.crc8_j1850(b"123456789") == 0x4B
    assert crc8_bitwise(b"123456789") == 0x4B


@given(st.binary(max_size=16))
@FUZZ
def test_crc_table_matches_bitwise(data: bytes) -> None:
    assert codec.crc8_j1850(data) == crc8_bitwise(data)


@pytest.mark.parametrize("name,msg,counter,arb,payload", GOLDEN, ids=[g[0] for g in GOLDEN])
def test_golden_vectors(name: str, msg, counter, arb: int, payload: str) -> None:
    frame = codec.encode(msg, counter or 0)
    assert frame.arbitration_id == arb
    assert frame.data.hex() == payload
    back = codec.decode(Frame(arb, bytes.fromhex(payload)))
    assert type(back) is type(msg)
    if isinstance(msg, EncoderSample):
        assert (back.left_counts, back.right_counts) == (codec.wrap_counts(msg.left_counts),
                                                          codec.wrap_counts(msg.right_counts))
    elif isinstance(msg, Heartbeat):
        assert (back.role, back.state, back.uptime_ms, back.protocol_version) == (
            msg.role, msg.state, msg.uptime_ms, codec.PROTOCOL_VERSION)
    else:
        assert back == msg


@pytest.mark.parametrize("name,msg,counter,arb,payload", GOLDEN, ids=[g[0] for g in GOLDEN])
def test_golden_vectors_decode_with_cantools(name: str, msg, counter, arb: int, payload: str) -> None:
    """The external tool (cantools, masked ids as `cantools decode -m 0x1f`) agrees with every golden frame."""
    dbmsg = codec.DB.get_message_by_frame_id(arb)
    got = dbmsg.decode(bytes.fromhex(payload), decode_choices=False)
    if "crc" in got:
        data = bytes.fromhex(payload)
        assert got["crc"] == crc8_bitwise(bytes((arb & 0xFF, arb >> 8)) + data[1:])
        assert got["counter"] == counter
    assert dbmsg.length == len(payload) // 2


def test_golden_motor_command_by_hand() -> None:
    """Bit positions and CRC of one frame, worked out by hand."""
    # node 1, command 1 -> id 0x021. torque_left 1.2345 N·m / 0.0005 = 2469 = 0x09A5 at byte 2..3 (LE);
    # torque_right -0.5 / 0.0005 = -1000 = 0xFC18 at byte 4..5; byte 1 = counter 3 | enable << 4 = 0x13.
    body = bytes([0x13, 0xA5, 0x09, 0x18, 0xFC, 0x00, 0x00])
    crc = crc8_bitwise(bytes([0x21, 0x00]) + body)  # data id: id low byte, id high byte
    assert crc == 0x96
    assert codec.encode_motor_command(MotorCommand(1, 1.2345, -0.5, True), 3).data == bytes([crc]) + body


def test_golden_imu_bits_by_hand() -> None:
    word = int.from_bytes(bytes.fromhex("932f0338bfeac1f9"), "little")

    def field(start: int, n: int) -> int:
        raw = (word >> start) & ((1 << n) - 1)
        return raw - (1 << n) if raw >> (n - 1) else raw

    assert word & 0xFF == 0x93 and (word >> 8) & 0xF == 15
    assert [field(12, 13), field(25, 13), field(38, 13), field(51, 13)] == [50, -100, 1962, -200]


def test_command_numbers_and_ids() -> None:
    cmds = {m.name: m.command for m in codec.MESSAGES.values()}
    assert cmds == {"MotorCommand": 1, "Imu": 2, "Encoders": 3, "MotorStatus": 4, "HeartbeatFirmware": 28,
                    "HeartbeatDriver": 29, "HeartbeatImu": 30, "HeartbeatEncoders": 31}
    assert codec.arbitration_id("Imu", 63) == 63 << 5 | 2 == 0x7E2
    assert {m.name for m in codec.MESSAGES.values() if m.safety} == {"MotorCommand", "Imu", "Encoders"}
    for name in codec.HEARTBEAT_BY_ROLE.values():
        assert codec.MESSAGES[name].cycle_time_s == pytest.approx(0.1)
    for bad in (0, 64, -1, 1.0):
        with pytest.raises(ProtocolError):
            codec.arbitration_id("Imu", bad)


def test_clipping_to_dbc_range_and_nan() -> None:
    f = codec.encode_motor_command(MotorCommand(1, 100.0, -math.inf, True), 0)
    back = codec.decode(f)
    assert (back.torque_left_nm, back.torque_right_nm) == (16.0, -16.0)
    imu = codec.decode(codec.encode_imu(ImuSample(1, 50.0, -50.0, 1e9, -1e9), 0))
    assert (imu.gyro_pitch_rad_s, imu.gyro_yaw_rad_s, imu.accel_x_m_s2, imu.accel_z_m_s2) == pytest.approx(
        (8.19, -8.192, 20.475, -20.48))
    with pytest.raises(ProtocolError, match="NaN"):
        codec.encode_motor_command(MotorCommand(1, math.nan, 0.0, True), 0)
    with pytest.raises(ProtocolError):
        codec.encode_imu(ImuSample(1, 0.0, 0.0, 0.0, math.nan), 0)
    with pytest.raises(ProtocolError):
        codec.encode_encoders(EncoderSample(1, math.inf, 0), 0)


def test_counter_wraps_mod_16() -> None:
    frames = [codec.encode_imu(ImuSample(7, 0.0, 0.0, 0.0, 9.81), i) for i in range(40)]
    assert [codec.frame_counter(f) for f in frames] == [i % 16 for i in range(40)]
    rx = codec.E2EReceiver()
    assert all(rx.accept(f) is not None for f in frames)
    assert rx.accepted == 40 and rx.rejected == 0


def _imu(counter: int, node: int = 1) -> Frame:
    return codec.encode_imu(ImuSample(node, 0.1, 0.0, 0.0, 9.81), counter)


def test_rejection_reasons() -> None:
    good = _imu(0)
    cases = {
        "bad_crc": Frame(good.arbitration_id, bytes([good.data[0] ^ 0x01]) + good.data[1:]),
        "wrong_length": Frame(good.arbitration_id, good.data[:7]),
        "unknown_id": Frame(1 << 5 | 9, good.data),
        "error_frame": Frame(0x40, bytes(8), is_error_frame=True, is_extended_id=True),
        "remote_frame": Frame(good.arbitration_id, b"", is_remote_frame=True, dlc=8),
        "extended_id": Frame(good.arbitration_id, good.data, is_extended_id=True),
    }
    for reason, frame in cases.items():
        with pytest.raises(FrameRejected) as ei:
            codec.decode(frame)
        assert ei.value.reason == reason
    # node 0 is reserved, and ids above 11 bits are not ours
    for arb in (2, 0x800 | 2):
        with pytest.raises(FrameRejected, match="unknown_id"):
            codec.decode(Frame(arb, good.data))
    # the id is in the CRC: the same payload under another node's id fails
    with pytest.raises(FrameRejected, match="bad_crc"):
        codec.decode(Frame(2 << 5 | 2, good.data))
    # bad enum value
    st_frame = codec.encode_motor_status(MotorStatus(1, DriverState.IDLE))
    with pytest.raises(FrameRejected, match="bad_value"):
        codec.decode(Frame(st_frame.arbitration_id, bytes([0x0F]) + st_frame.data[1:]))


def test_e2e_receiver_counts() -> None:
    rx = codec.E2EReceiver()
    assert rx.accept(_imu(5)) is not None          # first frame from an id: accepted
    assert rx.accept(_imu(5)) is None              # repeated
    assert rx.accept(_imu(6)) is not None
    assert rx.accept(_imu(9)) is None              # skipped (resynchronises on 9)
    assert rx.accept(_imu(10)) is not None
    assert rx.accept(_imu(11, node=2)) is not None  # separate state per arbitration id
    bad = _imu(11)
    assert rx.accept(Frame(bad.arbitration_id, bytes([bad.data[0] ^ 0xFF]) + bad.data[1:])) is None
    assert rx.accept(_imu(11)) is not None          # bad CRC did not advance the counter
    assert rx.accept(Frame(1 << 5 | 9, bytes(8))) is None  # command 9 is not in the DBC
    assert rx.accept(Frame(bad.arbitration_id, bad.data + b"\x00")) is None
    assert rx.accepted == 5
    assert rx.counts["repeated_counter"] == 1
    assert rx.counts["skipped_counter"] == 1
    assert rx.counts["bad_crc"] == 1
    assert rx.counts["unknown_id"] == 1
    assert rx.counts["wrong_length"] == 1
    assert rx.rejected == 5
    # counter wrap 15 -> 0 is in sequence
    rx2 = codec.E2EReceiver()
    assert rx2.accept(_imu(15)) is not None and rx2.accept(_imu(0)) is not None
    # non-safety frames have no counter: the same heartbeat twice is fine
    hb = codec.encode_heartbeat(Heartbeat(1, NodeRole.IMU, SensorNodeState.OK, 1))
    assert rx2.accept(hb) is not None and rx2.accept(hb) is not None


@given(arb=st.integers(min_value=0, max_value=0x1FFFFFFF), data=st.binary(max_size=9),
       ext=st.booleans(), err=st.booleans(), rtr=st.booleans(),
       dlc=st.one_of(st.none(), st.integers(min_value=0, max_value=15)))
@FUZZ
def test_fuzz_accept_never_raises(arb: int, data: bytes, ext: bool, err: bool, rtr: bool, dlc) -> None:
    rx = codec.E2EReceiver()
    frame = Frame(arb, data, is_extended_id=ext, is_error_frame=err, is_remote_frame=rtr, dlc=dlc)
    out = rx.accept(frame)
    assert (out is None) == (rx.rejected == 1)
    assert rx.accepted + rx.rejected == 1


@given(node=st.integers(1, 63), cmd=st.sampled_from(sorted(codec.MESSAGES_BY_COMMAND)),
       data=st.binary(min_size=0, max_size=8))
@FUZZ
def test_fuzz_protocol_ids_random_payload(node: int, cmd: int, data: bytes) -> None:
    """Random payloads under real ids: never crash; a CRC-valid safety frame always decodes."""
    rx = codec.E2EReceiver()
    arb = node << 5 | cmd
    info = codec.MESSAGES_BY_COMMAND[cmd]
    if info.safety and len(data) == 8:
        data = bytes((codec.e2e_crc(arb, data),)) + data[1:]
    out = rx.accept(Frame(arb, data))
    if info.safety and len(data) == 8:
        assert out is not None


def _cantools_roundtrip(name: str, node: int, values: dict) -> dict:
    """encode -> decode through cantools itself (values clipped to the DBC range first, as documented)."""
    dbmsg = codec.DB.get_message_by_name(name)
    clipped = {}
    for sig in dbmsg.signals:
        v = values.get(sig.name, 0)
        clipped[sig.name] = min(max(v, sig.minimum), sig.maximum)
    data = dbmsg.encode(clipped, strict=True)
    return dbmsg.decode(data, decode_choices=False), data


finite = st.floats(allow_nan=False, allow_infinity=True, width=64)
nice = st.floats(min_value=-30.0, max_value=30.0, allow_nan=False)
val = st.one_of(finite, nice, st.integers(-100, 100).map(lambda i: i * 0.0025))


@given(node=st.integers(1, 63), v=st.tuples(val, val, val, val), counter=st.integers(0, 15))
@FUZZ
def test_imu_codec_equals_cantools_and_quantise(node: int, v: tuple, counter: int) -> None:
    names = ("gyro_pitch_rad_s", "gyro_yaw_rad_s", "accel_x_m_s2", "accel_z_m_s2")
    frame = codec.encode_imu(ImuSample(node, *v), counter)
    ref, ref_data = _cantools_roundtrip("Imu", node, {**dict(zip(names, v)), "counter": counter})
    assert frame.data[1:] == ref_data[1:]                       # same bits as cantools
    assert frame.data[0] == codec.e2e_crc(frame.arbitration_id, ref_data)
    back = codec.decode(frame)
    ours = [getattr(back, n) for n in names]
    assert ours == [ref[n] for n in names]
    q = quantise.quantise_imu(*(np.array([x]) for x in v))
    assert np.array(ours).tobytes() == np.concatenate(q).tobytes()  # bit for bit


@given(node=st.integers(1, 63), tl=val, tr=val, en=st.booleans(), counter=st.integers(0, 15))
@FUZZ
def test_motor_command_codec_equals_cantools_and_quantise(node: int, tl: float, tr: float, en: bool,
                                                          counter: int) -> None:
    frame = codec.encode_motor_command(MotorCommand(node, tl, tr, en), counter)
    ref, ref_data = _cantools_roundtrip("MotorCommand", node, {"torque_left_nm": tl, "torque_right_nm": tr,
                                                               "enable": int(en), "counter": counter})
    assert frame.data[1:] == ref_data[1:]
    back = codec.decode(frame)
    assert (back.torque_left_nm, back.torque_right_nm, back.enable) == (
        ref["torque_left_nm"], ref["torque_right_nm"], bool(ref["enable"]))
    ql, qr = quantise.quantise_motor_command([tl], [tr])
    assert np.array([back.torque_left_nm, back.torque_right_nm]).tobytes() == np.concatenate([ql, qr]).tobytes()


@given(node=st.integers(1, 63), left=st.integers(-2**40, 2**40), right=st.integers(-2**40, 2**40))
@FUZZ
def test_encoder_wrap_equals_cantools_and_quantise(node: int, left: int, right: int) -> None:
    frame = codec.encode_encoders(EncoderSample(node, left, right), 1)
    wl, wr = codec.wrap_counts(left), codec.wrap_counts(right)
    ref, ref_data = _cantools_roundtrip("Encoders", node, {"left_counts": wl, "right_counts": wr, "counter": 1})
    assert frame.data[1:] == ref_data[1:]
    back = codec.decode(frame)
    assert (back.left_counts, back.right_counts) == (ref["left_counts"], ref["right_counts"]) == (wl, wr)
    assert quantise.wrap_encoder_counts([left, right]).tolist() == [wl, wr]
    # the modular unwrap recovers any step smaller than 2**23 counts
    step = (left % 2**23) - 2**22
    assert codec.unwrap_counts(left, codec.wrap_counts(left + step)) == left + step
    assert quantise.unwrap_encoder_counts([left], [codec.wrap_counts(left + step)]).tolist() == [left + step]


def test_quantise_vectorised_shapes_and_nan() -> None:
    g = np.linspace(-10, 10, 1001)
    out = quantise.quantise_imu(g, g, g * 3, g * 3)
    assert all(o.shape == g.shape for o in out)
    assert out[0].max() == pytest.approx(8.19) and out[2].min() == pytest.approx(-20.48)
    assert np.all(np.abs(np.round(out[0] / 0.002) * 0.002 - out[0]) < 1e-12)
    with pytest.raises(ProtocolError):
        quantise.quantise_motor_command([0.0, np.nan], [0.0, 0.0])
    assert quantise.wrap_encoder_counts(np.array([2**23, -2**23 - 1, 5])).tolist() == [-2**23, 2**23 - 1, 5]


def test_status_and_heartbeat_roundtrip_all_values() -> None:
    for state in DriverState:
        for flags in (FaultFlags.NONE, FaultFlags.OVERCURRENT | FaultFlags.UNDERVOLTAGE,
                      FaultFlags(sum(int(f) for f in FaultFlags))):
            s = MotorStatus(9, state, flags, -1.5, 2.25, 48.5)
            assert codec.decode(codec.encode_motor_status(s)) == s
    for role, enum_cls in ((NodeRole.FIRMWARE, FirmwareState), (NodeRole.MOTOR_DRIVER, DriverState),
                           (NodeRole.IMU, SensorNodeState), (NodeRole.ENCODERS, SensorNodeState)):
        for state in enum_cls:
            hb = codec.decode(codec.encode_heartbeat(Heartbeat(11, role, state, 2**32 + 5)))
            assert (hb.role, hb.state, hb.uptime_ms) == (role, state, 5)
            assert isinstance(hb.state, enum_cls)


def test_docs_protocol_table_matches_dbc(repo_root) -> None:
    """docs/can.md lists every DBC message with its command number and length."""
    import re

    text = (repo_root / "docs" / "can.md").read_text()
    rows = {m.group(2): (int(m.group(1)), int(m.group(3)))
            for m in re.finditer(r"^\| (\d+) \| `(\w+)` \| [^|]* \| (\d+) \|", text, re.M)}
    assert rows == {m.name: (m.command, m.length) for m in codec.MESSAGES.values()}


# ------------------------------------------------ hal.fastpath: the generated pack/unpack, against cantools
@functools.lru_cache(maxsize=None)
def _all_signal_codecs(name: str):
    names = tuple(s.name for s in codec.DB.get_message_by_name(name).signals)
    return names, fastpath.pack_function(name, names), fastpath.unpack_function(name, names)


@pytest.mark.parametrize("name", sorted(codec.MESSAGES))
@given(raw=st.binary(min_size=8, max_size=8), frac=st.floats(-0.49, 0.49))
@settings(max_examples=300, deadline=None, database=None, suppress_health_check=[HealthCheck.too_slow])
def test_fastpath_equals_cantools_on_every_dbc_message(name: str, raw: bytes, frac: float) -> None:
    """The fast path, generated for every signal of every DBC message, decodes any payload to cantools'
    values (same Python types) and packs any in-range values to cantools' bytes; the typed codec's own
    functions (a subset of the signals) agree too."""
    dbmsg = codec.DB.get_message_by_name(name)
    names, pack, unpack = _all_signal_codecs(name)
    data = raw[:dbmsg.length]
    word = int.from_bytes(data, "little")
    ref = dbmsg.decode(data, decode_choices=False)
    assert [(v, type(v)) for v in unpack(word)] == [(ref[n], type(ref[n])) for n in names]
    assert codec._UNPACK.get(name, lambda w: ())(word) == tuple(ref[n] for n in codec._SIGS.get(name, ()))
    values = {}
    for sig in dbmsg.signals:  # off the grid by up to half a step, then clipped to the DBC range
        v = ref[sig.name] + (frac * sig.conversion.scale if sig.conversion.scale != 1 else 0)
        values[sig.name] = min(max(v, sig.minimum), sig.maximum)
    want = dbmsg.encode(values, strict=False)
    assert pack(*(values[n] for n in names)).to_bytes(dbmsg.length, "little") == want


# --------------------------------------------------------------- decode_signals (the recorder's decoder)
def _same_signals(got: dict, ref: dict) -> None:
    """Same keys in the same order, same values and the same Python types (JSON output depends on all three)."""
    assert list(got) == list(ref)
    assert [(v, type(v)) for v in got.values()] == [(v, type(v)) for v in ref.values()]


def _outcome(fn, frame: Frame):
    try:
        return "ok", fn(frame)
    except FrameRejected as exc:
        return "rejected", (exc.reason, str(exc))


@pytest.mark.parametrize("name,msg,counter,arb,payload", GOLDEN, ids=[g[0] for g in GOLDEN])
def test_decode_signals_golden_equals_cantools(name: str, msg, counter, arb: int, payload: str) -> None:
    data = bytes.fromhex(payload)
    info, sig = codec.decode_signals(Frame(arb, data))
    assert info.name == codec.DB.get_message_by_frame_id(arb).name
    _same_signals(sig, codec.DB.decode_message(arb & codec.COMMAND_MASK, data, decode_choices=False))


@given(node=st.one_of(st.integers(1, 63), st.integers(0, 64)),
       cmd=st.one_of(st.sampled_from(sorted(codec.MESSAGES_BY_COMMAND)), st.integers(0, 31)),
       raw=st.binary(min_size=9, max_size=9), cut=st.integers(0, 9), clean=st.booleans(),
       dlc=st.one_of(st.none(), st.integers(0, 9)), ext=st.booleans(), remote=st.booleans(), error=st.booleans())
@settings(max_examples=2000, deadline=None, database=None, suppress_health_check=[HealthCheck.too_slow])
def test_decode_signals_equals_decode_then_cantools(node: int, cmd: int, raw: bytes, cut: int, clean: bool, dlc,
                                                    ext: bool, remote: bool, error: bool) -> None:
    """On any frame: rejected exactly when decode() rejects it (same reason and text), else cantools' values."""
    arb = node << 5 | cmd
    info = codec.MESSAGES_BY_COMMAND.get(cmd)
    if clean and info is not None:  # the message's length, a valid CRC, no flags: mostly accepted frames
        data = raw[:info.length]
        if info.safety:
            data = bytes((codec.e2e_crc(arb, data),)) + data[1:]
        frame = Frame(arb, data)
    else:
        data = raw[:cut]
        frame = Frame(arb, data, dlc=dlc, is_extended_id=ext, is_remote_frame=remote, is_error_frame=error)
    want = _outcome(codec.decode, frame)
    got = _outcome(codec.decode_signals, frame)
    assert got[0] == want[0]
    if want[0] == "rejected":
        assert got[1] == want[1]
    else:
        m, sig = got[1]
        assert m.command == cmd
        _same_signals(sig, codec.DB.decode_message(cmd, data, decode_choices=False))


def test_decode_signals_every_state_value() -> None:
    """Each state of the DBC's VAL_ tables decodes, and one outside is bad_value (as decode())."""
    for name in (codec.MOTOR_STATUS, *codec.HEARTBEAT_BY_ROLE.values()):
        m = codec.DB.get_message_by_name(name)
        states = sorted(m.get_signal_by_name("state").choices)
        length = m.signals[0].length
        for value in [*states, max(states) + 1, (1 << length) - 1]:
            data = bytes((value,)) + bytes(m.length - 1)
            frame = Frame(1 << 5 | m.frame_id, data)
            assert _outcome(codec.decode_signals, frame)[0] == _outcome(codec.decode, frame)[0]
            if value in states:
                _same_signals(codec.decode_signals(frame)[1], m.decode(data, decode_choices=False))
