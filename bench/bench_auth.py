"""Message authentication cost (comms.auth): tagging and verifying one message, beside the bare codec.

Per message, in the same process and interleaved in short blocks (best block of each):

- sign: ``encode_beacon`` + :meth:`comms.auth.Signer.sign` (HMAC-SHA256/64, what cars use) against
  ``encode_beacon`` alone; Ed25519 signing of a reference (what the remote uses) against
  ``encode_reference`` alone.
- verify: :meth:`comms.auth.Verifier.verify` + ``decode_beacon`` against ``decode_beacon`` alone;
  Ed25519 likewise on a reference.
- the 100-car receive rate: one receiver verifying and decoding a beacon of each of 100 senders in turn
  (the CPU a receiver spends a message, no transport), target >= 5,000 msg/s.

These are the figures the choice of tag rests on (``comms/auth.py``'s docstring).
"""
from __future__ import annotations

import sys
import time
from collections.abc import Callable
from pathlib import Path

sys.path.insert(0, str(Path(__file__).resolve().parent.parent))

from cryptography.hazmat.primitives.asymmetric.ed25519 import Ed25519PrivateKey  # noqa: E402

from comms import auth  # noqa: E402
from comms import messages as msg  # noqa: E402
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
    ]


if __name__ == "__main__":
    from tools.bench import print_table

    print_table(run())
