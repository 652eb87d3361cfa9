"""comms.auth: the signed trailer's bytes (golden vectors) and every rejection of the verifier. Pure."""
from __future__ import annotations

import hashlib
import struct

import pytest
from cryptography.hazmat.primitives.asymmetric.ed25519 import Ed25519PrivateKey

from base.errors import BeaconRejected, ProtocolError
from comms import auth
from comms import messages as msg

SECRET_A = bytes(range(32))
SECRET_B = bytes(range(32, 64))
T0 = 1_700_000_000_000_000  # [us]
KA = "dualbeacon/fleet0/beacon/A"
KREF = "dualbeacon/fleet0/reference"


def _hmac_sha256_by_hand(key: bytes, data: bytes) -> bytes:
    """RFC 2104 spelt out with hashlib only (an implementation independent of the hmac module)."""
    key = key.ljust(64, b"\0")
    inner = hashlib.sha256(bytes(k ^ 0x36 for k in key) + data).digest()
    return hashlib.sha256(bytes(k ^ 0x5C for k in key) + inner).digest()


class Clock:
    def __init__(self, t: int) -> None:
        self.t = t

    def __call__(self) -> int:
        return self.t


def test_golden_vector_hmac_trailer() -> None:
    s = auth.Signer("car-A", SECRET_A, Clock(T0))
    out = s.sign(KA, b"DB\x01\x01payload")
    assert out.hex() == ("444201017061796c6f6164" "1eecef133bc6758e" "6361722d41" + "00" * 15 + "00401e18240a0600"
                         "01")
    message, tag, head = out[:-37], out[-37:-29], out[-29:]
    assert tag == _hmac_sha256_by_hand(SECRET_A, KA.encode() + b"\0" + message + head)[:8]
    assert struct.unpack("<20sQB", head) == (b"car-A".ljust(20, b"\0"), T0, auth.HMAC)
    t = auth.split(out)
    assert (t.message, t.sender, t.ts_us, t.scheme, t.tag) == (message, "car-A", T0, auth.HMAC, tag)


def test_golden_vector_rfc4231_case_2() -> None:
    # RFC 4231 test case 2, through hmac_tag's framing: key "Jefe", data "what do ya want for nothing?"
    data = b"what do ya want for nothing?"
    tag = auth.hmac_tag(b"Jefe", data[:4].decode(), data[5:])  # "what" + NUL replaces the space
    assert _hmac_sha256_by_hand(b"Jefe", b"what\0" + data[5:])[:8] == tag
    assert auth.hmac_tag(b"Jefe", "", b"")[:8] != tag
    full = _hmac_sha256_by_hand(b"Jefe", data)
    assert full.hex() == "5bdcc146bf60754e6a042426089575c75a003f089d2739839dec58b964ec3843"


def test_signed_beacon_round_trip_and_ed25519() -> None:
    b = msg.Beacon(1.5, "A", 7, 1.0, 0.5, 1.0, 0.5)
    s = auth.Signer("car-A", SECRET_A, Clock(T0))
    v = auth.Verifier({"car-A": SECRET_A})
    sender, inner = v.verify(KA, s.sign(KA, msg.encode_beacon(b)), T0)
    assert sender == "car-A" and msg.decode_beacon(inner, KA) == b
    ed = Ed25519PrivateKey.generate()
    rs = auth.Signer("remote", ed, Clock(T0))
    signed = rs.sign(KREF, b"ref")
    assert len(signed) == 3 + auth.TRAILER_LEN[auth.ED25519]
    assert auth.Verifier({"remote": ed.public_key()}).verify(KREF, signed, T0) == ("remote", b"ref")


def test_signer_timestamps_strictly_increase_on_a_still_clock() -> None:
    s = auth.Signer("car-A", SECRET_A, Clock(T0))
    ts = [auth.split(s.sign(KA, b"x")).ts_us for _ in range(3)]
    assert ts == [T0, T0 + 1, T0 + 2]


def _reason(v: auth.Verifier, key: str, payload: bytes, now: int = T0) -> str:
    with pytest.raises(BeaconRejected) as exc:
        v.verify(key, payload, now)
    return exc.value.reason


def test_rejections_by_reason() -> None:
    v = auth.Verifier({"car-A": SECRET_A, "car-B": SECRET_B})
    a = auth.Signer("car-A", SECRET_A, Clock(T0))
    good = a.sign(KA, b"msg")
    assert _reason(v, KA, b"msg") == "unsigned"
    assert _reason(v, KA, good[:-30] + bytes([good[-30] ^ 1]) + good[-29:]) == "bad_tag"
    assert _reason(v, KA, good[:-2] + bytes([good[-2] ^ 1]) + good[-1:]) == "bad_tag"  # timestamp altered
    assert _reason(v, KA, b"mXg" + good[3:]) == "bad_tag"  # message altered
    assert _reason(v, "dualbeacon/fleet0/beacon/B", good) == "bad_tag"  # moved to another key
    c = auth.Signer("car-C", SECRET_A, Clock(T0))
    assert _reason(v, KA, c.sign(KA, b"msg")) == "unknown_sender"
    # B's secret, claiming to be A: the tag does not verify with A's
    forged = auth.Signer("car-A", SECRET_B, Clock(T0)).sign(KA, b"msg")
    assert _reason(v, KA, forged) == "bad_tag"
    # B honestly signs, on A's beacon key: authentic, but B may not send there
    b_on_a = auth.Signer("car-B", SECRET_B, Clock(T0)).sign(KA, b"msg")
    assert _reason(v, KA, b_on_a) == "key_mismatch"
    assert _reason(v, KREF, a.sign(KREF, b"ref")) == "key_mismatch"  # only the remote sends references
    future = auth.Signer("car-A", SECRET_A, Clock(T0 + auth.MAX_FUTURE_US + 1)).sign(KA, b"msg")
    assert _reason(v, KA, future) == "future"
    old = auth.Signer("car-A", SECRET_A, Clock(T0 - auth.MAX_AGE_US - 1)).sign(KA, b"msg")
    assert _reason(v, KA, old) == "replay"
    assert v.verify(KA, good, T0)[0] == "car-A"
    assert _reason(v, KA, good) == "replay"
    assert set(auth.AUTH_REJECT_REASONS) >= {"unsigned", "bad_tag", "unknown_sender", "key_mismatch", "replay",
                                             "future"}


def test_reordering_window() -> None:
    clock = Clock(T0)
    s = auth.Signer("car-A", SECRET_A, clock)
    v = auth.Verifier({"car-A": SECRET_A}, reorder_window_us=1000)
    m = []
    for dt_us in (0, 400, 800, 1600):
        clock.t = T0 + dt_us
        m.append(s.sign(KA, b"m"))
    now = T0 + 2000
    v.verify(KA, m[0], now)
    v.verify(KA, m[2], now)
    v.verify(KA, m[1], now)  # older than the newest, inside the window, not seen: accepted
    assert _reason(v, KA, m[1], now) == "replay"  # seen
    v.verify(KA, m[3], now)
    assert _reason(v, KA, m[0], now) == "replay"  # below the window


def test_nothing_unauthentic_advances_state() -> None:
    """A forged timestamp far ahead, a forged tag, an unknown sender: the real sender's next message passes."""
    clock = Clock(T0)
    real = auth.Signer("car-A", SECRET_A, clock)
    v = auth.Verifier({"car-A": SECRET_A, "car-B": SECRET_B})
    v.verify(KA, real.sign(KA, b"m"), clock.t)
    attacker = auth.Signer("car-A", b"\x99" * 32, Clock(T0 + 10**12))
    for _ in range(3):
        assert _reason(v, KA, attacker.sign(KA, b"evil"), clock.t) == "bad_tag"
    # a member's valid tag on A's key (key_mismatch) with a timestamp far ahead advances nothing for A
    jump = auth.Signer("car-B", SECRET_B, Clock(T0 + auth.MAX_FUTURE_US // 2)).sign(KA, b"evil")
    assert _reason(v, KA, jump, clock.t) == "key_mismatch"
    clock.t += 20_000
    assert v.verify(KA, real.sign(KA, b"m"), clock.t) == ("car-A", b"m")


def test_scheme_confusion_is_a_bad_tag() -> None:
    ed = Ed25519PrivateKey.generate()
    v = auth.Verifier({"remote": ed.public_key(), "car-A": SECRET_A})
    hmac_as_remote = auth.Signer("remote", b"\x01" * 32, Clock(T0)).sign(KREF, b"ref")
    assert _reason(v, KREF, hmac_as_remote) == "bad_tag"
    ed_as_car = auth.Signer("car-A", ed, Clock(T0)).sign(KA, b"m")
    assert _reason(v, KA, ed_as_car) == "bad_tag"


def test_member_ids_and_expected_signer() -> None:
    assert auth.member_id("car", "A") == "car-A" and auth.member_id("remote") == "remote"
    for bad in [("car", None), ("remote", "A"), ("pilot", None), ("car", "x" * 17)]:
        with pytest.raises(ProtocolError):
            auth.member_id(*bad)
    assert auth.expected_signer(msg.beacon_key("f", "B")) == "car-B"
    assert auth.expected_signer(msg.telemetry_key("f", "B")) == "car-B"
    assert auth.expected_signer(msg.reference_key("f")) == "remote"
    assert auth.expected_signer("dualbeacon/f/command/stop") == "remote"
    assert auth.expected_signer(msg.plant_key("f")) == "plant"
    assert auth.expected_signer(msg.alive_key("f", "A")) is None


def test_memory_is_bounded_and_eviction_never_reopens_a_replay() -> None:
    clock = Clock(T0)
    s = auth.Signer("car-A", SECRET_A, clock)
    v = auth.Verifier({"car-A": SECRET_A}, reorder_window_us=10**9, max_age_us=10**10)
    sent = []
    for i in range(auth.SEEN_MAX + 50):
        clock.t = T0 + 10 * i
        sent.append(s.sign(KA, b"m"))
    skipped = sent.pop(3)  # never delivered: inside the window, so it could still arrive late
    for p in sent:
        v.verify(KA, p, clock.t)
    assert len(v._state["car-A"].seen) <= auth.SEEN_MAX
    for p in (sent[0], sent[100], sent[-1]):
        assert _reason(v, KA, p, clock.t) == "replay"
    assert _reason(v, KA, skipped, clock.t) == "replay"  # evicted below the raised floor: refused, not reopened


def test_zero_reordering_window_takes_only_newer() -> None:
    clock = Clock(T0)
    s = auth.Signer("car-A", SECRET_A, clock)
    v = auth.Verifier({"car-A": SECRET_A}, reorder_window_us=0)
    first, second = s.sign(KA, b"1"), s.sign(KA, b"2")
    v.verify(KA, second, T0)
    assert _reason(v, KA, first, T0) == "replay" and _reason(v, KA, second, T0) == "replay"
    assert v.verify(KA, s.sign(KA, b"3"), T0)[1] == b"3"


def test_threads_signing_with_one_key_never_share_a_timestamp():
    """The remote signs references and commands from two threads with one key: every timestamp differs."""
    import threading

    from comms.auth import Signer

    s = Signer("remote", b"k" * 32, lambda: 1_000_000)   # a clock that stands still: only the sequence moves
    heads: list[bytes] = []
    lock = threading.Lock()

    def work() -> None:
        mine = [s.sign("dualbeacon/f/reference", b"x")[-37:] for _ in range(2000)]
        with lock:
            heads.extend(mine)

    ts = [threading.Thread(target=work) for _ in range(4)]
    for t in ts:
        t.start()
    for t in ts:
        t.join()
    assert len(set(heads)) == len(heads) == 8000
