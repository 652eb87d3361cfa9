"""End-to-end message authentication for Zenoh payloads: a signed trailer, and its stateful check. No I/O.

A signed payload is the message's own bytes (:mod:`comms.messages`), then the tag, then a fixed
29-byte head at the very end (so it is found without knowing the scheme):

=========  ========  ==========================================================
from end   type      field
=========  ========  ==========================================================
-29-N      8s / 64s  ``tag`` (N = 8 for :data:`HMAC`, 64 for :data:`ED25519`)
-29        20s       ``sender``: the signer's member id (``car-A``, ``remote``), ASCII, NUL padded
-9         u64       ``ts_us``: the signer's clock [us since the Unix epoch], strictly increasing
-1         u8        ``scheme``: :data:`HMAC` or :data:`ED25519`
=========  ========  ==========================================================

The tag covers the key expression the payload is put on, a NUL, the message and the 29-byte head,
so a message cannot be moved to another key, another sender or another time.

- :data:`HMAC`: HMAC-SHA256 truncated to 64 bits with the sender's secret (MAVLink 2 signs
  with 48). Every receiver of that sender holds the secret. Cars sign their beacons so:
  ~1-4 us a tag, where Ed25519 costs ~70 us to sign and ~250 us to verify
  (``bench/bench_auth.py``), which a 50 Hz beacon per neighbour cannot afford.
- :data:`ED25519`: a 64-byte signature; receivers hold only the public key. The remote signs
  the reference and fleet commands so: they are aperiodic (a few a second), and a car that
  is stolen, which holds every key it verifies, still cannot forge them.

:class:`Verifier` rejects, with a :class:`base.errors.BeaconRejected` whose ``reason`` is one
of :data:`AUTH_REJECT_REASONS`, and only a payload whose tag verifies changes its state, so
nothing an outsider sends can lock the real sender out.
"""
from __future__ import annotations

import hashlib
import hmac
import re
import struct
import threading
import time
from collections import deque
from collections.abc import Callable, Mapping
from dataclasses import dataclass
from typing import Any

from cryptography.exceptions import InvalidSignature
from cryptography.hazmat.primitives.asymmetric.ed25519 import Ed25519PrivateKey, Ed25519PublicKey

from base.errors import BeaconRejected, ProtocolError

#: Tag schemes (the trailer's ``scheme`` byte).
HMAC = 1
ED25519 = 2
TAG_LEN = {HMAC: 8, ED25519: 64}
HEAD_STRUCT = struct.Struct("<20sQB")
#: Signed trailer sizes by scheme [bytes].
TRAILER_LEN = {s: HEAD_STRUCT.size + n for s, n in TAG_LEN.items()}
_HEAD_LEN, _HMAC_LEN = HEAD_STRUCT.size, TAG_LEN[HMAC]
_TS_UNPACK = struct.Struct("<Q").unpack_from
_HEAD_PACK = HEAD_STRUCT.pack

#: Reasons a signed payload is rejected (``BeaconRejected.reason``), counted beside those of
#: :data:`comms.messages.REJECT_REASONS`.
AUTH_REJECT_REASONS = ("unsigned", "bad_tag", "unknown_sender", "key_mismatch", "replay", "future")

#: Member ids: a role, or ``car-<robot id>``.
MEMBER_RE = re.compile(r"^(remote|recorder|plant|router|car-[A-Za-z0-9_]{1,16})$")

#: Default window [us] below a sender's newest timestamp in which a not-yet-seen one is still accepted
#: (two paths to one receiver, e.g. a router and a direct link, may reorder).
REORDER_WINDOW_US = 200_000
#: Default bound [us] on how far a timestamp may lie ahead of the receiver's clock (hosts run NTP).
MAX_FUTURE_US = 2_000_000
#: Default bound [us] on how old the first message of a sender may be (older: a replay from an earlier run).
MAX_AGE_US = 5_000_000
#: Timestamps remembered per sender above its floor (more raise the floor: only newer ones then pass).
SEEN_MAX = 256


def member_id(role: str, robot: str | None = None) -> str:
    """The member id (the certificate's CN and the trailer's sender) of a role.

    Parameters
    ----------
    role : str
        ``car``, ``remote``, ``recorder``, ``plant`` or ``router`` (a ``zenohd``, which signs nothing).
    robot : str or None
        The car's robot id (``car`` only).

    Raises
    ------
    ProtocolError
        Unknown role, a car without a robot id, or an id that is not 1-16 letters, digits or ``_``.
    """
    mid = f"car-{robot}" if role == "car" else role
    if (role == "car") != (robot is not None) or not MEMBER_RE.match(mid):
        raise ProtocolError(f"member {role!r} {robot!r}: expected car + a robot id, or remote, recorder, plant, router")
    return mid


def expected_signer(key_expr: str) -> str | None:
    """Who alone may sign a message on ``key_expr``: ``car-<id>`` for its beacon, telemetry and acks,
    ``remote`` for the reference and commands, ``plant`` for the plant's truth; None for another key.

    Parameters
    ----------
    key_expr : str
        e.g. ``dualbeacon/fleet0/beacon/A``.
    """
    parts = key_expr.split("/")
    if len(parts) == 4 and parts[2] in ("beacon", "telemetry", "ack"):
        return f"car-{parts[3]}"
    if len(parts) == 3 and parts[2] == "reference" or len(parts) >= 4 and parts[2] == "command":
        return "remote"
    if len(parts) == 3 and parts[2] == "plant":
        return "plant"
    return None


def hmac_tag(secret: bytes, key_expr: str, signed: bytes) -> bytes:
    """The 64-bit truncated HMAC-SHA256 over ``key_expr``, a NUL, then ``signed`` (message + 29-byte head)."""
    return hmac.digest(secret, key_expr.encode() + b"\0" + signed, hashlib.sha256)[:TAG_LEN[HMAC]]


class Signer:
    """Appends a signed trailer to each payload of one member.

    Parameters
    ----------
    sender : str
        This member's id (:func:`member_id`).
    key : bytes or Ed25519PrivateKey
        The HMAC secret (32 bytes), or the Ed25519 private key.
    clock_us : callable
        Wall clock [us since the epoch]; the signer keeps its timestamps strictly increasing
        over it, so two messages in one microsecond still differ.
    """

    def __init__(self, sender: str, key: bytes | Ed25519PrivateKey, clock_us: Callable[[], int]) -> None:
        if not MEMBER_RE.match(sender):
            raise ProtocolError(f"signer {sender!r} is not a member id")
        self.sender = sender
        self._sender_raw = sender.encode("ascii")
        if isinstance(key, Ed25519PrivateKey):
            self.scheme, self._ed = ED25519, key
        elif isinstance(key, bytes) and len(key) >= 16:
            self.scheme, self._secret = HMAC, key
        else:
            raise ProtocolError(f"signing key of {sender}: expected an HMAC secret of >= 16 bytes or an "
                                f"Ed25519 private key, got {type(key).__name__}")
        self._clock_us = clock_us
        self._last_us = 0
        self._stamp = threading.Lock()   # threads that sign with one key share its timestamp sequence
        self._kx: dict[str, bytes] = {}

    def sign(self, key_expr: str, payload: bytes) -> bytes:
        """``payload`` + the trailer for ``key_expr``.

        Parameters
        ----------
        key_expr : str
            The exact key the payload is put on.
        payload : bytes
            An encoded message.
        """
        with self._stamp:
            ts = max(int(self._clock_us()), self._last_us + 1)
            self._last_us = ts
        head = _HEAD_PACK(self._sender_raw, ts, self.scheme)
        if self.scheme == HMAC:
            kx = self._kx.get(key_expr)
            if kx is None:
                kx = self._kx[key_expr] = key_expr.encode() + b"\0"
            return payload + hmac.digest(self._secret, kx + payload + head, "sha256")[:_HMAC_LEN] + head
        signed = payload + head
        return payload + self._ed.sign(key_expr.encode() + b"\0" + signed) + head


@dataclass(frozen=True)
class Trailer:
    """A payload split from its trailer (nothing verified yet)."""

    message: bytes
    sender: str
    ts_us: int
    scheme: int
    signed: bytes  # what the tag covers after the key: message + head
    tag: bytes


def split(payload: bytes) -> Trailer:
    """Split a signed payload into the message and its trailer (no check of the tag).

    Raises
    ------
    BeaconRejected
        ``unsigned``: too short, an unknown scheme, or a sender that is not a member id.
    """
    payload = bytes(payload)
    h = HEAD_STRUCT.size
    if len(payload) >= h:
        raw, ts, scheme = HEAD_STRUCT.unpack_from(payload, len(payload) - h)
        n = TAG_LEN.get(scheme)
        sender = raw.rstrip(b"\0").decode("ascii", "replace")
        if n is not None and len(payload) >= h + n and MEMBER_RE.match(sender):
            message = payload[:-h - n]
            return Trailer(message, sender, ts, scheme, message + payload[-h:], payload[-h - n:-h])
    raise BeaconRejected("unsigned", f"{len(payload)} bytes carry no valid signed trailer")


@dataclass
class _Fresh:
    """A sender's freshness: its newest timestamp, the floor at or below which all is refused, and the
    timestamps accepted above the floor (in arrival order, and as a set) [us]."""

    newest: int
    floor: int
    order: deque[int]
    seen: set[int]


class Verifier:
    """Checks signed payloads: tag, sender, key, freshness; counts nothing itself (the caller does).

    Parameters
    ----------
    keys : mapping of str to bytes or Ed25519PublicKey
        Member id -> its HMAC secret or Ed25519 public key: the senders this receiver trusts
        (a revoked member is simply absent).
    reorder_window_us, max_future_us, max_age_us : int
        See :data:`REORDER_WINDOW_US`, :data:`MAX_FUTURE_US`, :data:`MAX_AGE_US` [us].
    """

    def __init__(self, keys: Mapping[str, bytes | Ed25519PublicKey], *, reorder_window_us: int = REORDER_WINDOW_US,
                 max_future_us: int = MAX_FUTURE_US, max_age_us: int = MAX_AGE_US) -> None:
        self.keys = dict(keys)
        self._by_raw = {m.encode("ascii").ljust(20, b"\0"): (m, k) for m, k in self.keys.items()}
        self._kx: dict[str, bytes] = {}
        self._signer_of: dict[str, str] = {}
        self.reorder_window_us = int(reorder_window_us)
        self.max_future_us = int(max_future_us)
        self.max_age_us = int(max_age_us)
        self._state: dict[str, _Fresh] = {}

    def verify(self, key_expr: str, payload: bytes, now_us: int) -> tuple[str, bytes]:
        """Check one received payload.

        Parameters
        ----------
        key_expr : str
            The key it arrived on.
        payload : bytes
            Received bytes.
        now_us : int
            The receiver's wall clock [us since the epoch].

        Returns
        -------
        tuple of (str, bytes)
            The signer's member id and the message without its trailer.

        Raises
        ------
        BeaconRejected
            ``unsigned``, ``unknown_sender``, ``bad_tag``, ``key_mismatch`` (a valid tag by a member
            who may not send on this key), ``replay`` (not newer than the sender's newest outside the
            reordering window, seen before, or too old for a first message) or ``future``.
        """
        # Fast path for a trusted HMAC sender: one unpack, one dict lookup, one HMAC; the rest as split().
        n = len(payload) - _HEAD_LEN - _HMAC_LEN
        hit = self._by_raw.get(payload[n + _HMAC_LEN:n + _HMAC_LEN + 20]) if n >= 0 else None
        if hit is not None and payload[-1] == HMAC and type(hit[1]) is bytes:
            sender, key = hit
            kx = self._kx.get(key_expr)
            if kx is None:
                kx = self._kx[key_expr] = key_expr.encode() + b"\0"
            message, head = payload[:n], payload[n + _HMAC_LEN:]
            if not hmac.compare_digest(hmac.digest(key, kx + message + head, "sha256")[:_HMAC_LEN],
                                       payload[n:n + _HMAC_LEN]):
                raise BeaconRejected("bad_tag", f"HMAC of {sender} on {key_expr}")
            ts = _TS_UNPACK(head, 20)[0]
        else:
            sender, message, ts = self._verify_checked(key_expr, payload)
        # authentic from here on: only now may the sender's state change
        want = self._signer_of.get(key_expr)
        if want is None:
            want = self._signer_of[key_expr] = expected_signer(key_expr) or ""
        if want and want != sender:
            raise BeaconRejected("key_mismatch", f"{sender} signed a message on {key_expr} (only {want} may)")
        self._fresh(sender, ts, int(now_us))
        return sender, message

    def _verify_checked(self, key_expr: str, payload: bytes) -> tuple[str, bytes, int]:
        t = split(payload)
        key = self.keys.get(t.sender)
        if key is None:
            raise BeaconRejected("unknown_sender", f"{t.sender!r} is not a trusted member")
        if t.scheme == HMAC:
            if not isinstance(key, bytes) or not hmac.compare_digest(hmac_tag(key, key_expr, t.signed), t.tag):
                raise BeaconRejected("bad_tag", f"HMAC of {t.sender} on {key_expr}")
        else:
            if not isinstance(key, Ed25519PublicKey):
                raise BeaconRejected("bad_tag", f"{t.sender} signs with HMAC, not Ed25519")
            try:
                key.verify(t.tag, key_expr.encode() + b"\0" + t.signed)
            except InvalidSignature:
                raise BeaconRejected("bad_tag", f"Ed25519 of {t.sender} on {key_expr}") from None
        return t.sender, t.message, t.ts_us

    def _fresh(self, sender: str, ts: int, now: int) -> None:
        if ts > now + self.max_future_us:
            raise BeaconRejected("future", f"{sender}: timestamp {(ts - now) / 1e6:.3f} s ahead")
        st = self._state.get(sender)
        if (st is not None and st.newest < ts and st.order and len(st.order) < SEEN_MAX
                and st.order[0] > ts - self.reorder_window_us):
            st.newest = ts  # in order, nothing to prune: the common case
            st.seen.add(ts)
            st.order.append(ts)
            return
        if st is None:
            if ts < now - self.max_age_us:
                raise BeaconRejected("replay", f"{sender}: first message {(now - ts) / 1e6:.3f} s old")
            self._state[sender] = _Fresh(ts, ts - 1, deque([ts]), {ts})
            return
        if ts <= st.newest and (ts <= st.floor or ts <= st.newest - self.reorder_window_us or ts in st.seen):
            raise BeaconRejected("replay", f"{sender}: timestamp {ts} not newer than {st.newest}")
        st.newest = max(st.newest, ts)
        st.seen.add(ts)
        st.order.append(ts)
        # below the floor everything is refused, so what lies there need not be remembered
        st.floor = max(st.floor, st.newest - self.reorder_window_us)
        order, seen = st.order, st.seen
        while order and (order[0] <= st.floor or len(order) > SEEN_MAX):
            old = order.popleft()
            seen.discard(old)
            st.floor = max(st.floor, old)

    def forget(self, sender: str) -> None:
        """Drop a sender's freshness state (tests; never needed on a restart: timestamps are wall clock)."""
        self._state.pop(sender, None)


def wall_us() -> int:
    """The wall clock [us since the Unix epoch]: what signers stamp and verifiers compare with."""
    return time.time_ns() // 1000


class Guard:
    """One process's signer and verifier behind a lock: what :class:`comms.link.BeaconLink` and the remote call.

    Parameters
    ----------
    signer : Signer or None
        Signs what this process puts (None: it puts nothing signed).
    verifier : Verifier or None
        Checks what it receives (None: it verifies nothing).
    clock_us : callable
        Receive clock for the verifier [us since the epoch].
    """

    def __init__(self, signer: Signer | None, verifier: Verifier | None,
                 clock_us: Callable[[], int] = wall_us) -> None:
        self.signer, self.verifier, self._clock_us = signer, verifier, clock_us
        self._lock = threading.Lock()

    def sign(self, key_expr: str, payload: bytes) -> bytes:
        """``payload`` signed for ``key_expr`` (called from one thread per signer)."""
        if self.signer is None:
            raise ProtocolError(f"no signing key to sign {key_expr}")
        return self.signer.sign(key_expr, payload)

    def open(self, key_expr: str, payload: bytes) -> bytes:
        """The message inside a verified payload (thread-safe).

        Raises
        ------
        BeaconRejected
            As :meth:`Verifier.verify`; ``unknown_sender`` when this guard verifies nothing.
        """
        if self.verifier is None:
            raise BeaconRejected("unknown_sender", "this process trusts no sender")
        with self._lock:
            return self.verifier.verify(key_expr, payload, self._clock_us())[1]

    def wrap(self, validator: Any) -> "SignedValidator":
        """A beacon validator that verifies first (:class:`SignedValidator`)."""
        return SignedValidator(self, validator)


class SignedValidator:
    """:class:`comms.neighbours.BeaconValidator`'s interface, verifying each payload's tag before it.

    Rejections are counted in the inner validator's ``counts`` under :data:`AUTH_REJECT_REASONS`.
    """

    def __init__(self, guard: Guard, inner: Any) -> None:
        self.guard, self.inner = guard, inner
        self.counts: dict[str, int] = inner.counts
        for r in AUTH_REJECT_REASONS:
            self.counts.setdefault(r, 0)

    @property
    def accepted(self) -> int:
        return int(self.inner.accepted)

    @property
    def rejected(self) -> int:
        return int(self.inner.rejected)

    def forget(self, robot_id: str) -> None:
        """Forget a sender's sequence (its freshness stays: its timestamps are wall clock)."""
        self.inner.forget(robot_id)

    def accept(self, key: str, payload: bytes, now_s: float) -> Any:
        """The beacon, or None when rejected (and counted), as ``BeaconValidator.accept``."""
        try:
            message = self.guard.open(key, payload)
        except BeaconRejected as exc:
            self.counts[exc.reason] = self.counts.get(exc.reason, 0) + 1
            return None
        except Exception:  # noqa: BLE001 - a bad payload must never reach the caller
            self.counts["internal"] = self.counts.get("internal", 0) + 1
            return None
        return self.inner.accept(key, message, now_s)
