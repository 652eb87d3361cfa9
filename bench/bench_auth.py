"""Message authentication cost (comms.auth): tagging and verifying one message, beside the bare codec.

Per message, in the same process and interleaved in short blocks (best block of each):

- sign: ``encode_beacon`` + :meth:`comms.auth.Signer.sign` (HMAC-SHA256/64, what cars use) against
  ``encode_beacon`` alone; Ed25519 signing of a reference (what the remote uses) against
  ``encode_reference`` alone.
- verify: :meth:`comms.auth.Verifier.verify` + ``decode_beacon`` against ``decode_beacon`` alone;
  Ed25519 likewise on a reference.
- the 100-car receive rate: one receiver verifying and decoding a beacon of each of 100 senders in turn
  (the CPU a receiver spends a message, no transport), target >= 5,000 msg/s.

- beacon latency, secured against unsecured, in the same run: one car's :class:`comms.link.BeaconLink`
  to another's over real Zenoh on loopback, ``tcp/`` against ``tls/`` with mutual TLS, the ACL and
  signed beacons; both pairs in this process, in interleaved blocks of spaced beacons (one clock,
  ``perf_counter``, stamps and receives). Targets: added p50 <= 30 us, added p99 <= 100 us.

These are the figures the choice of tag rests on (``comms/auth.py``'s docstring).
"""
from __future__ import annotations

import sys
import time
from collections.abc import Callable
from pathlib import Path

sys.path.insert(0, str(Path(__file__).resolve().parent.parent))

from cryptography.hazmat.primitives.asymmetric.ed25519 import Ed25519PrivateKey  # noqa: E402

from comms import auth, keystore, tls  # noqa: E402
from comms import messages as msg  # noqa: E402
from comms.link import BeaconLink  # noqa: E402
from comms.session import loopback_mesh  # noqa: E402
from tools.bench import Figure  # noqa: E402

BLOCK = 2_000
BLOCKS = 15
KEY = "dualbeacon/fleet0/beacon/A"
KREF = "dualbeacon/fleet0/reference"


class _Clock:
    """A clock that advances 1 ms a call: every signed message is fresh for the verifier."""

    def __init__(self) -> None:
        self.t = time.time_ns() // 1000

    def __call__(self) -> int:
        self.t += 1000
        return self.t


def _per_call(fn: Callable[[int], object], n: int) -> float:
    t0 = time.perf_counter()
    fn(n)
    return (time.perf_counter() - t0) / n


def _best(pairs: list[tuple[Callable[[int], object], Callable[[int], object]]], n: int,
          blocks: int) -> list[tuple[float, float]]:
    """For each (value, baseline) pair: the best block's seconds per call of each, interleaved."""
    best = [[float("inf"), float("inf")] for _ in pairs]
    for _ in range(blocks):
        for i, (val, base) in enumerate(pairs):
            best[i][1] = min(best[i][1], _per_call(base, n))
            best[i][0] = min(best[i][0], _per_call(val, n))
    return [(a, b) for a, b in best]


LAT_BLOCK = 50
LAT_ROUNDS = 30
GAP_S = 0.002


MODES = ("plain", "tls", "secured")


def _pair(mode: str, root: Path) -> tuple[BeaconLink, BeaconLink, list[float]]:
    """Car A -> car B: ``plain``, ``tls`` (mutual TLS + ACL, unsigned) or ``secured`` (and signed beacons);
    returns the links and B's list of one-way latencies [s]."""
    cfgs = loopback_mesh(2)
    got: list[float] = []
    guards: list[auth.Guard | None] = [None, None]
    if mode != "plain":
        access = tls.acl("bench", tls.rights("bench", {"A": [], "B": ["A"]}, []))
        cfgs = [tls.secure(c, keystore.credentials(root, f"car-{r}"), access) for c, r in zip(cfgs, "AB")]
    if mode == "secured":
        guards = [auth.Guard(keystore.signer(root, "car-A", auth.wall_us), None),
                  auth.Guard(None, keystore.verifier(root, ["car-A"]))]
    a = BeaconLink(cfgs[0], "bench", "A", [], False, guard=guards[0])
    b = BeaconLink(cfgs[1], "bench", "B", ["A"], False, guard=guards[1],
                   on_beacon=lambda bc, _rx: got.append(time.perf_counter() - bc.timestamp_s))
    return a, b, got


def _latency() -> list[Figure]:
    import statistics
    import tempfile

    from tools import keys

    with tempfile.TemporaryDirectory() as tmp:
        root = Path(tmp) / "keys"
        keys.init(root, "bench", ["A", "B"], ["127.0.0.1"])
        pairs = {name: _pair(name, root) for name in MODES}
        try:
            seq = dict.fromkeys(pairs, 0)
            for name, (a, b, got) in pairs.items():  # connected, and warm
                end = time.monotonic() + 10.0
                while len(got) < 20 and time.monotonic() < end:
                    a.publish_beacon(msg.Beacon(time.perf_counter(), "A", seq[name], 0.0, 0.0, 0.0, 0.0))
                    seq[name] += 1
                    time.sleep(0.01)
                got.clear()
            sent = dict.fromkeys(pairs, 0)
            for rnd in range(LAT_ROUNDS):
                for name in MODES[rnd % 3:] + MODES[:rnd % 3]:
                    a = pairs[name][0]
                    for _ in range(LAT_BLOCK):
                        a.publish_beacon(msg.Beacon(time.perf_counter(), "A", seq[name], 0.0, 0.0, 0.0, 0.0))
                        seq[name] += 1
                        sent[name] += 1
                        time.sleep(GAP_S)
            time.sleep(0.3)
            lat = {name: sorted(p[2]) for name, p in pairs.items()}
        finally:
            for a, b, _ in pairs.values():
                a.close()
                b.close()

    def q(v: list[float], f: float) -> float:
        return v[min(len(v) - 1, int(f * len(v)))] * 1e6 if v else float("nan")

    p50 = {k: statistics.median(v) * 1e6 if v else float("nan") for k, v in lat.items()}
    p99 = {k: q(v, 0.99) for k, v in lat.items()}
    add50, add99 = p50["secured"] - p50["plain"], p99["secured"] - p99["plain"]
    lost = {k: sent[k] - len(v) for k, v in lat.items()}
    return [
        Figure("beacon one-way p50, secured (tls + ACL + HMAC)", p50["secured"], "us", "plain tcp, unsigned",
               p50["plain"], f"added <= 30 (added {add50:.0f})", add50 <= 30),
        Figure("beacon one-way p99, secured (tls + ACL + HMAC)", p99["secured"], "us", "plain tcp, unsigned",
               p99["plain"], f"added <= 100 (added {add99:.0f})", add99 <= 100),
        Figure("beacon one-way p50, mutual TLS + ACL only", p50["tls"], "us", "plain tcp, unsigned", p50["plain"]),
        Figure("beacons lost, secured", lost["secured"], "msgs", "plain", lost["plain"]),
    ]


def run() -> list[Figure]:
    beacon = msg.Beacon(1.0, "A", 1, 1.0, 0.5, 1.0, 0.5)
    ref = msg.Reference(1.0, 1, 0.0, 0.5)
    secret = bytes(range(32))
    ed = Ed25519PrivateKey.generate()
    clock = _Clock()
    car, remote = auth.Signer("car-A", secret, clock), auth.Signer("remote", ed, clock)
    raw_b, raw_r = msg.encode_beacon(beacon), msg.encode_reference(ref)
    n_sig = BLOCK * BLOCKS * 2 + 10
    signed_b = [car.sign(KEY, raw_b) for _ in range(n_sig)]
    signed_r = [remote.sign(KREF, raw_r) for _ in range(BLOCK // 10 * BLOCKS + 10)]
    wide = {"max_age_us": 10**12, "max_future_us": 10**12}  # the bench signs ahead of time on a fast clock
    verifier = auth.Verifier({"car-A": secret, "remote": ed.public_key()}, **wide)
    it_b, it_r = iter(signed_b), iter(signed_r)
    now = clock.t + 1000

    def sign_b(n: int) -> None:
        for _ in range(n):
            car.sign(KEY, msg.encode_beacon(beacon))

    def enc_b(n: int) -> None:
        for _ in range(n):
            msg.encode_beacon(beacon)

    def verify_b(n: int) -> None:
        for _ in range(n):
            msg.decode_beacon(verifier.verify(KEY, next(it_b), now)[1], KEY)

    def dec_b(n: int) -> None:
        for _ in range(n):
            msg.decode_beacon(raw_b, KEY)

    def sign_r(n: int) -> None:
        for _ in range(n):
            remote.sign(KREF, msg.encode_reference(ref))

    def enc_r(n: int) -> None:
        for _ in range(n):
            msg.encode_reference(ref)

    def verify_r(n: int) -> None:
        for _ in range(n):
            msg.decode_reference(verifier.verify(KREF, next(it_r), now)[1], KREF)

    def dec_r(n: int) -> None:
        for _ in range(n):
            msg.decode_reference(raw_r, KREF)

    (sb, eb), (vb, db) = _best([(sign_b, enc_b), (verify_b, dec_b)], BLOCK, BLOCKS)
    (sr, er), (vr, dr) = _best([(sign_r, enc_r), (verify_r, dec_r)], BLOCK // 10, BLOCKS)

    # 100 senders, one receiver: a beacon of each in turn
    ids = [f"R{i}" for i in range(100)]
    keys = {f"car-{r}": bytes([i]) * 32 for i, r in enumerate(ids)}
    signers = [auth.Signer(f"car-{r}", keys[f"car-{r}"], clock) for r in ids]
    fleet = [(msg.beacon_key("fleet0", r), s) for r, s in zip(ids, signers)]
    rounds = 30
    stream = [(k, s.sign(k, msg.encode_beacon(msg.Beacon(1.0, r, j, 1.0, 0.5, 1.0, 0.5))))
              for j in range(rounds) for r, (k, s) in zip(ids, fleet)]
    plain = [(k, msg.encode_beacon(msg.Beacon(1.0, r, 0, 1.0, 0.5, 1.0, 0.5))) for r, (k, _) in zip(ids, fleet)]
    v100 = auth.Verifier(keys, **wide)
    now = clock.t + 1000
    t0 = time.perf_counter()
    for k, p in stream:
        msg.decode_beacon(v100.verify(k, p, now)[1], k)
    rate = len(stream) / (time.perf_counter() - t0)
    t0 = time.perf_counter()
    for _ in range(rounds):
        for k, p in plain:
            msg.decode_beacon(p, k)
    base_rate = len(stream) / (time.perf_counter() - t0)

    us = 1e6
    return [
        Figure("beacon encode + HMAC tag", sb * us, "us/msg", "encode_beacon", eb * us),
        Figure("beacon HMAC verify + decode", vb * us, "us/msg", "decode_beacon", db * us),
        Figure("reference encode + Ed25519 sign", sr * us, "us/msg", "encode_reference", er * us),
        Figure("reference Ed25519 verify + decode", vr * us, "us/msg", "decode_reference", dr * us),
        Figure("100 senders: verify + decode", rate, "msg/s", "decode only", base_rate, ">= 5000", rate >= 5000),
        *_latency(),
    ]


if __name__ == "__main__":
    from tools.bench import print_table

    print_table(run())
