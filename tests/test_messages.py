"""comms.messages: golden byte vectors, round trips, every rejection reason; keys."""
from __future__ import annotations

import math
import struct

import pytest
from hypothesis import given, settings
from hypothesis import strategies as st

from comms import messages as m
from comms.messages import Beacon, Reference, SafetyMode, Telemetry
from base.errors import BeaconRejected, ProtocolError

BEACON = Beacon(1.5, "A", 7, 1.25, -0.5, 2.0, 0.25, SafetyMode.DEGRADED)
BEACON_HEX = ("44420101" "000000000000f83f" "07000000" "41000000000000000000000000000000"
              "000000000000f43f" "000000000000e0bf" "0000000000000040" "000000000000d03f" "02")
REFERENCE = Reference(2.0, 3, 4.5, 0.5, 0.0)
REFERENCE_HEX = ("44420102" "0000000000000040" "03000000" "0000000000001240" "000000000000e03f" "0000000000000000")
TELEMETRY = Telemetry(3.0, "B", 9, SafetyMode.DEGRADED, ("A",), {"pitch_rad": 0.125})
TELEMETRY_BODY = b'{"fields":{"pitch_rad":0.125},"missing_ids":["A"]}'
TELEMETRY_HEX = ("44420103" "0000000000000840" "09000000" "42000000000000000000000000000000" "02" "32000000"
                 + TELEMETRY_BODY.hex())

TRUTH = m.PlantTruth(0.25, 5, (m.CarTruth("A", 1.0, 0.5, -0.125, 0.0, 0.0, 0.0, 0.25, -0.25, False),
                                m.CarTruth("B", 2.0, 0.0, 1.5, 0.0, 0.0, 0.0, 0.0, 0.0, True)))
TRUTH_HEX = ("44420104" "000000000000d03f" "05000000" "02"
             "41000000000000000000000000000000" "000000000000f03f" "000000000000e03f" "000000000000c0bf"
             + "0000000000000000" * 3 + "000000000000d03f" "000000000000d0bf" "00"
             "42000000000000000000000000000000" "0000000000000040" "0000000000000000" "000000000000f83f"
             + "0000000000000000" * 5 + "01")

KEY_A = "dualbeacon/fleet0/beacon/A"


def test_golden_beacon() -> None:
    raw = m.encode_beacon(BEACON)
    assert raw.hex() == BEACON_HEX
    assert len(raw) == 65 == m.BEACON_STRUCT.size
    assert m.decode_beacon(bytes.fromhex(BEACON_HEX), KEY_A) == BEACON


def test_golden_reference() -> None:
    raw = m.encode_reference(REFERENCE)
    assert raw.hex() == REFERENCE_HEX
    assert len(raw) == 40
    assert m.decode_reference(bytes.fromhex(REFERENCE_HEX), "dualbeacon/fleet0/reference") == REFERENCE


def test_golden_telemetry() -> None:
    raw = m.encode_telemetry(TELEMETRY)
    assert raw.hex() == TELEMETRY_HEX
    assert len(raw) == 37 + len(TELEMETRY_BODY)
    assert m.decode_telemetry(raw, "dualbeacon/fleet0/telemetry/B") == TELEMETRY


def test_golden_plant_truth() -> None:
    raw = m.encode_plant_truth(TRUTH)
    assert raw.hex() == TRUTH_HEX
    assert len(raw) == 17 + 2 * 81 == m.PLANT_TRUTH_HEAD_STRUCT.size + 2 * m.CAR_TRUTH_STRUCT.size
    assert m.decode_plant_truth(raw) == TRUTH
    assert TRUTH.cars[1].fields() == {"x_m": 2.0, "v_m_s": 0.0, "pitch_rad": 1.5, "pitch_rate_rad_s": 0.0,
                                      "yaw_rad": 0.0, "yaw_rate_rad_s": 0.0, "torque_left_nm": 0.0,
                                      "torque_right_nm": 0.0, "fallen": True}
    assert m.plant_key("fleet0") == "dualbeacon/fleet0/plant"
    assert m.parse_key("dualbeacon/fleet0/plant") == ("fleet0", "plant", None)


def test_plant_truth_rejections() -> None:
    raw = bytes.fromhex(TRUTH_HEX)
    for bad, reason in ((raw[:-1], "decode"), (raw + b"\0", "decode"), (raw[:16], "decode"), (raw[:17], "decode"),
                        (raw[:2] + b"\x02" + raw[3:], "version"), (raw[:-1] + b"\x02", "decode"),
                        (raw[:17] + b"\xff" * 16 + raw[33:], "decode"),
                        (raw[:4] + struct.pack("<d", math.nan) + raw[12:], "non_finite")):
        with pytest.raises(BeaconRejected) as ei:
            m.decode_plant_truth(bad)
        assert ei.value.reason == reason, (bad.hex(), ei.value)
    nan_car = m.PlantTruth(1.0, 1, (m.CarTruth("A", math.nan, math.inf, 0, 0, 0, 0, 0, 0),))
    back = m.decode_plant_truth(m.encode_plant_truth(nan_car))  # a diverged simulation is still logged
    assert math.isnan(back.cars[0].x_m) and back.cars[0].v_m_s == math.inf
    with pytest.raises(ProtocolError):
        m.encode_plant_truth(m.PlantTruth(1.0, 1, (m.CarTruth("A/B", 0, 0, 0, 0, 0, 0, 0, 0),)))
    with pytest.raises(ProtocolError):
        m.encode_plant_truth(m.PlantTruth(1.0, 1, tuple(m.CarTruth("A", 0, 0, 0, 0, 0, 0, 0, 0)
                                                         for _ in range(256))))


TRUTH_BATCH = m.PlantTruthBatch(100.5, (TRUTH, m.PlantTruth(0.255, 6, TRUTH.cars[:1])), (100.25, 100.375))
TRUTH_BATCH_HEX = ("44420105" "0000000000205940" "02"
                   "0000000000105940" + TRUTH_HEX
                   + "0000000000185940" "44420104" "52b81e85eb51d03f" "06000000" "01" + TRUTH_HEX[34:34 + 162])


def test_golden_plant_truth_batch() -> None:
    raw = m.encode_plant_truth_batch(TRUTH_BATCH)
    assert raw.hex() == TRUTH_BATCH_HEX
    assert len(raw) == 13 + (8 + 17 + 2 * 81) + (8 + 17 + 81)
    assert m.decode_plant_truth_batch(raw) == TRUTH_BATCH
    assert m.MsgType(raw[3]) is m.MsgType.PLANT_TRUTH_BATCH


def test_plant_truth_batch_rejections() -> None:
    raw = bytes.fromhex(TRUTH_BATCH_HEX)
    first = 13 + 8 + 17 + 2 * 81
    for bad, reason in ((raw[:-1], "decode"), (raw + b"\0", "decode"), (raw[:12], "decode"),
                        (raw[:12] + b"\0", "decode"),                       # no step
                        (raw[:12] + b"\x03" + raw[13:], "decode"),          # a third step announced, none sent
                        (raw[:first + 10], "decode"),                        # the second step cut short
                        (raw[:2] + b"\x02" + raw[3:], "version"),
                        (raw[:3] + b"\x04" + raw[4:], "decode"),            # a lone PlantTruth's type
                        (raw[:4] + struct.pack("<d", math.inf) + raw[12:], "non_finite"),
                        (raw[:13] + struct.pack("<d", math.nan) + raw[21:], "non_finite"),   # a sample time
                        (raw[:21] + raw[21:23] + b"\x07" + raw[24:], "version")):         # a step's own version
        with pytest.raises(BeaconRejected) as ei:
            m.decode_plant_truth_batch(bad)
        assert ei.value.reason == reason, (bad.hex(), ei.value)
    for steps, sampled in (((), ()), ((TRUTH,), ()), ((TRUTH,) * 256, (1.0,) * 256)):
        with pytest.raises(ProtocolError):
            m.encode_plant_truth_batch(m.PlantTruthBatch(1.0, steps, sampled))


def test_telemetry_allows_non_finite_fields() -> None:
    t = Telemetry(1.0, "C", 1, SafetyMode.FAULT, (), {"u_n_m": math.nan, "x_m": math.inf})
    back = m.decode_telemetry(m.encode_telemetry(t))
    assert math.isnan(back.fields["u_n_m"]) and back.fields["x_m"] == math.inf


def test_keys() -> None:
    assert m.beacon_key("fleet0", "A") == KEY_A
    assert m.reference_key("f1") == "dualbeacon/f1/reference"
    assert m.telemetry_key("f1", "car_2") == "dualbeacon/f1/telemetry/car_2"
    assert m.alive_key("f1", "B") == "dualbeacon/f1/alive/B"
    assert m.fleet_wildcard("f1") == "dualbeacon/f1/**"
    assert m.parse_key(KEY_A) == ("fleet0", "beacon", "A")
    assert m.parse_key("dualbeacon/f1/reference") == ("f1", "reference", None)
    for bad in ("A/B", "*", "", "x" * 17, "a b"):
        with pytest.raises(ProtocolError):
            m.beacon_key("fleet0", bad)
    with pytest.raises(ProtocolError):
        m.parse_key("dualbeacon/f1/other/A")


def _reason(payload: bytes, key: str | None = KEY_A) -> str:
    with pytest.raises(BeaconRejected) as ei:
        m.decode_beacon(payload, key)
    return ei.value.reason


def test_reject_decode() -> None:
    good = m.encode_beacon(BEACON)
    assert _reason(b"") == "decode"
    assert _reason(good[:-1]) == "decode"
    assert _reason(good + b"\0") == "decode"
    assert _reason(b"XX" + good[2:]) == "decode"
    assert _reason(m.encode_reference(REFERENCE)) == "decode"          # wrong message type
    bad_mode = bytearray(good)
    bad_mode[-1] = 99
    assert _reason(bytes(bad_mode)) == "decode"
    bad_id = bytearray(good)
    bad_id[16:18] = b"/*"
    assert _reason(bytes(bad_id)) == "decode"
    assert _reason(good[:16] + b"\xff" * 16 + good[32:]) == "decode"


def test_reject_version() -> None:
    good = bytearray(m.encode_beacon(BEACON))
    good[2] = 2
    assert _reason(bytes(good)) == "version"
    assert _reason(b"DB\x09\x01" + b"\0" * 10) == "version"  # unknown version wins over the length


@pytest.mark.parametrize("fieldname", ["timestamp_s", "x_m", "v_m_s", "obs_x_m", "obs_v_m_s"])
@pytest.mark.parametrize("value", [math.nan, math.inf, -math.inf])
def test_reject_non_finite(fieldname: str, value: float) -> None:
    vals = dict(BEACON.__dict__)
    vals[fieldname] = value
    raw = m.BEACON_STRUCT.pack(m.MAGIC, m.VERSION, 1, vals["timestamp_s"], 7, b"A", vals["x_m"], vals["v_m_s"],
                               vals["obs_x_m"], vals["obs_v_m_s"], 2)
    assert _reason(raw) == "non_finite"


def test_reject_sender_mismatch() -> None:
    raw = m.encode_beacon(BEACON)
    assert _reason(raw, "dualbeacon/fleet0/beacon/B") == "sender_mismatch"
    assert _reason(raw, "dualbeacon/fleet0/telemetry/A") == "sender_mismatch"
    assert _reason(raw, "some/other/key") == "sender_mismatch"
    assert m.decode_beacon(raw, None) == BEACON  # no key: no sender check


def test_reference_rejections() -> None:
    raw = m.encode_reference(REFERENCE)
    for payload, reason in [(raw[:-1], "decode"), (raw[:2] + b"\x05" + raw[3:], "version"),
                            (m.REFERENCE_STRUCT.pack(m.MAGIC, 1, 2, 0.0, 1, math.nan, 0.0, 0.0), "non_finite")]:
        with pytest.raises(BeaconRejected) as ei:
            m.decode_reference(payload)
        assert ei.value.reason == reason
    with pytest.raises(BeaconRejected) as ei:
        m.decode_reference(raw, KEY_A)
    assert ei.value.reason == "sender_mismatch"


def test_telemetry_rejections() -> None:
    raw = m.encode_telemetry(TELEMETRY)
    for payload in (raw[:-1], raw + b"x", raw[:37] + b"{" * len(TELEMETRY_BODY)):
        with pytest.raises(BeaconRejected) as ei:
            m.decode_telemetry(payload)
        assert ei.value.reason == "decode"
    with pytest.raises(BeaconRejected) as ei:
        m.decode_telemetry(raw, "dualbeacon/fleet0/telemetry/A")
    assert ei.value.reason == "sender_mismatch"


def test_encode_errors() -> None:
    with pytest.raises(ProtocolError):
        m.encode_beacon(Beacon(0.0, "bad/id", 0, 0, 0, 0, 0))
    with pytest.raises(ProtocolError):
        m.encode_beacon(Beacon(0.0, "A", -1, 0, 0, 0, 0))
    with pytest.raises(ProtocolError):
        m.encode_beacon(Beacon(0.0, "A", 2**32, 0, 0, 0, 0))
    with pytest.raises(ProtocolError):
        m.encode_beacon(Beacon(0.0, "A", 0, 0, 0, 0, 0, mode=17))  # type: ignore[arg-type]


ids = st.from_regex(r"\A[A-Za-z0-9_]{1,16}\Z")
finite = st.floats(allow_nan=False, allow_infinity=False)


@settings(max_examples=200, deadline=None)
@given(ts=finite, rid=ids, seq=st.integers(0, 2**32 - 1), x=finite, v=finite, ox=finite, ov=finite,
       mode=st.sampled_from(list(SafetyMode)))
def test_beacon_round_trip(ts: float, rid: str, seq: int, x: float, v: float, ox: float, ov: float,
                           mode: SafetyMode) -> None:
    b = Beacon(ts, rid, seq, x, v, ox, ov, mode)
    assert m.decode_beacon(m.encode_beacon(b), m.beacon_key("f", rid)) == b


@settings(max_examples=300, deadline=None)
@given(st.binary(max_size=120))
def test_random_bytes_only_raise_beacon_rejected(data: bytes) -> None:
    for dec in (m.decode_beacon, m.decode_reference, m.decode_telemetry, lambda d, _k: m.decode_plant_truth(d)):
        try:
            dec(data, None)
        except BeaconRejected as exc:
            assert exc.reason in m.REJECT_REASONS


def test_struct_layouts_have_no_padding() -> None:
    assert m.BEACON_STRUCT.format.startswith("<") and m.BEACON_STRUCT.size == 4 + 8 + 4 + 16 + 4 * 8 + 1
    assert m.REFERENCE_STRUCT.size == 4 + 8 + 4 + 3 * 8
    assert m.TELEMETRY_HEAD_STRUCT.size == 4 + 8 + 4 + 16 + 1 + 4
    assert m.PLANT_TRUTH_HEAD_STRUCT.size == 4 + 8 + 4 + 1 and m.CAR_TRUTH_STRUCT.size == 16 + 8 * 8 + 1
    assert struct.calcsize("<d") == 8


# ---------------------------------------------------------------------------- fast paths (bench_beacons)

def test_fast_decode_builds_an_ordinary_beacon() -> None:
    import dataclasses

    raw = m.encode_beacon(BEACON)
    for _ in range(3):  # first call: checked path (fills the caches); then the fast path
        got = m.decode_beacon(raw, KEY_A)
        assert type(got) is Beacon and got == BEACON and hash(got) == hash(BEACON) and repr(got) == repr(BEACON)
        assert type(got.mode) is SafetyMode and dataclasses.asdict(got) == dataclasses.asdict(BEACON)
        with pytest.raises(dataclasses.FrozenInstanceError):
            got.x_m = 0.0  # type: ignore[misc]


def test_beacon_constructor_builds_an_ordinary_frozen_dataclass() -> None:
    """Beacon's one-dict __init__ behaves as the dataclass's would: positional, keywords, the default
    mode, equality and hash, asdict, replace, and no assignment afterwards."""
    import dataclasses

    by_kw = Beacon(timestamp_s=BEACON.timestamp_s, robot_id=BEACON.robot_id, seq=BEACON.seq, x_m=BEACON.x_m,
                   v_m_s=BEACON.v_m_s, obs_x_m=BEACON.obs_x_m, obs_v_m_s=BEACON.obs_v_m_s, mode=BEACON.mode)
    assert by_kw == BEACON and hash(by_kw) == hash(BEACON)
    assert [f.name for f in dataclasses.fields(Beacon)] == list(dataclasses.asdict(BEACON))
    assert Beacon(0.0, "A", 1, 0.0, 0.0, 0.0, 0.0).mode is SafetyMode.BALANCING
    moved = dataclasses.replace(BEACON, seq=BEACON.seq + 1)
    assert moved.seq == BEACON.seq + 1 and moved.x_m == BEACON.x_m and moved != BEACON
    with pytest.raises(dataclasses.FrozenInstanceError):
        by_kw.seq = 0  # type: ignore[misc]
    with pytest.raises(TypeError):
        Beacon(0.0, "A", 1, 0.0, 0.0, 0.0)  # type: ignore[call-arg]


def test_fast_paths_keep_every_check_once_the_caches_are_warm() -> None:
    raw = m.encode_beacon(BEACON)
    m.decode_beacon(raw, KEY_A)
    m.decode_beacon(raw, KEY_A)
    # finite values whose sum overflows: the one-expression finite test defers to the checked path
    big = Beacon(1.0, "A", 1, 1e308, 1e308, 1e308, 1e308)
    assert m.decode_beacon(m.encode_beacon(big), KEY_A) == big
    for value in (math.nan, math.inf, -math.inf):
        assert _reason(m.BEACON_STRUCT.pack(m.MAGIC, 1, 1, 1.0, 1, b"A", 0.0, value, 0.0, 0.0, 1)) == "non_finite"
    assert _reason(raw, "dualbeacon/fleet0/beacon/B") == "sender_mismatch"  # a cached key of another car
    m.decode_beacon(m.encode_beacon(Beacon(0.0, "B", 0, 0, 0, 0, 0)), "dualbeacon/fleet0/beacon/B")
    assert _reason(raw, "dualbeacon/fleet0/beacon/B") == "sender_mismatch"


def test_fast_encode_gives_the_checked_bytes() -> None:
    import numpy as np

    m.encode_beacon(BEACON)  # the id is cached from here on
    cases = [BEACON, Beacon(np.float64(1.5), "A", 7, np.float32(1.25), -0.5, 2, True, SafetyMode.DEGRADED),
             Beacon(1.5, "A", 7, 1.25, -0.5, 2.0, 0.25, 2)]  # type: ignore[arg-type]  # a plain int mode
    for b in cases:
        assert m.encode_beacon(b) == m.BEACON_STRUCT.pack(
            m.MAGIC, 1, 1, float(b.timestamp_s), int(b.seq), b"A", float(b.x_m), float(b.v_m_s), float(b.obs_x_m),
            float(b.obs_v_m_s), int(b.mode))
    assert m.encode_beacon(BEACON).hex() == BEACON_HEX
    for bad in (Beacon(0.0, "A", -1, 0, 0, 0, 0), Beacon(0.0, "A", 2**32, 0, 0, 0, 0),
                Beacon(0.0, "A", 0, "x", 0, 0, 0), Beacon(0.0, "A", 0, 0, 0, 0, 0, mode=17)):  # type: ignore[arg-type]
        with pytest.raises(ProtocolError):
            m.encode_beacon(bad)
