"""A fleet key directory (made by ``dualbeacon keys``): its layout, and loading it with every check first.

::

    DIR/ca.pem                 the fleet CA's certificate (public)
    DIR/ca.key                 the CA's private key (0600; stays on the machine that runs ``keys``)
    DIR/crl.pem                the revocation list, signed by the CA
    DIR/<member>/cert.pem      the member's certificate: CN = member id, SAN = its IP addresses
    DIR/<member>/key.pem       its TLS private key, EC P-256 (0600)
    DIR/<member>/hmac.key      a car's, the recorder's or the plant's HMAC secret, hex (0600; a router has none)
    DIR/<member>/ed25519.key   the remote's Ed25519 signing key (0600), and ed25519.pub

Every loader checks, before anything opens: the file exists, a private key is readable by its owner
only, the certificate is signed by the CA, in its validity period, not revoked, and names the member.
Each failure is a :class:`base.errors.ConfigError` naming the file.
"""
from __future__ import annotations

import datetime as dt
import os
import pathlib
import stat
from collections.abc import Callable, Iterable
from dataclasses import dataclass

from cryptography import x509
from cryptography.hazmat.primitives import serialization
from cryptography.hazmat.primitives.asymmetric.ed25519 import Ed25519PrivateKey, Ed25519PublicKey
from cryptography.x509.oid import NameOID

from base.errors import ConfigError
from comms.auth import MEMBER_RE, Signer, Verifier

CA_CERT, CA_KEY, CRL = "ca.pem", "ca.key", "crl.pem"
CERT, KEY, HMAC_KEY, ED_KEY, ED_PUB = "cert.pem", "key.pem", "hmac.key", "ed25519.key", "ed25519.pub"
#: Members whose messages are signed with Ed25519 (receivers hold only the public key).
ED25519_MEMBERS = frozenset({"remote"})


@dataclass(frozen=True)
class Credentials:
    """One member's checked TLS files (paths), for :func:`comms.tls.tls_settings`."""

    member: str
    ca: pathlib.Path
    cert: pathlib.Path
    key: pathlib.Path


def _need(path: pathlib.Path, what: str) -> pathlib.Path:
    if not path.is_file():
        raise ConfigError(str(path), what, "an existing file (made by 'dualbeacon keys init')", "missing")
    return path


def _private(path: pathlib.Path, what: str) -> bytes:
    _need(path, what)
    mode = stat.S_IMODE(path.stat().st_mode)
    if mode & 0o077:
        raise ConfigError(str(path), "permissions", f"a {what} readable by its owner only (chmod 600)",
                          oct(mode))
    return path.read_bytes()


def _pem_cert(path: pathlib.Path, what: str) -> x509.Certificate:
    try:
        return x509.load_pem_x509_certificate(_need(path, what).read_bytes())
    except ValueError as exc:
        raise ConfigError(str(path), what, "a PEM certificate", str(exc)) from None


def revoked_serials(root: str | os.PathLike[str]) -> frozenset[int]:
    """Serial numbers in ``DIR/crl.pem``, after checking the CA signed it.

    Raises
    ------
    ConfigError
        The list or the CA certificate is missing, unreadable, or not signed by that CA.
    """
    root = pathlib.Path(root)
    ca = _pem_cert(root / CA_CERT, "CA certificate")
    try:
        crl = x509.load_pem_x509_crl(_need(root / CRL, "revocation list").read_bytes())
    except ValueError as exc:
        raise ConfigError(str(root / CRL), "revocation list", "a PEM CRL", str(exc)) from None
    if not crl.is_signature_valid(ca.public_key()):
        raise ConfigError(str(root / CRL), "signature", f"a revocation list signed by the CA of {root / CA_CERT}")
    return frozenset(r.serial_number for r in crl)


def check_certificate(root: str | os.PathLike[str], member: str, now: dt.datetime | None = None) -> x509.Certificate:
    """Load ``DIR/<member>/cert.pem`` and check it against the fleet CA and revocation list.

    Raises
    ------
    ConfigError
        Missing, another CA's, not yet or no longer valid, revoked, or another member's.
    """
    root = pathlib.Path(root)
    if not MEMBER_RE.match(member):
        raise ConfigError(str(root), "member", "car-<robot id>, remote, recorder, plant or router", member)
    path = root / member / CERT
    ca, cert = _pem_cert(root / CA_CERT, "CA certificate"), _pem_cert(path, "certificate")
    try:
        cert.verify_directly_issued_by(ca)
    except Exception as exc:  # noqa: BLE001 - InvalidSignature, ValueError, TypeError: all "not the CA's"
        raise ConfigError(str(path), "issuer", f"a certificate signed by the fleet CA {root / CA_CERT}",
                          f"{cert.issuer.rfc4514_string()} ({type(exc).__name__})") from None
    now = now or dt.datetime.now(dt.timezone.utc)
    if not cert.not_valid_before_utc <= now <= cert.not_valid_after_utc:
        raise ConfigError(str(path), "validity", f"a certificate valid now ({now:%Y-%m-%d %H:%M} UTC)",
                          f"{cert.not_valid_before_utc:%Y-%m-%d} .. {cert.not_valid_after_utc:%Y-%m-%d}")
    if cert.serial_number in revoked_serials(root):
        raise ConfigError(str(path), "serial", "a certificate not in the revocation list", "revoked")
    cns = [a.value for a in cert.subject.get_attributes_for_oid(NameOID.COMMON_NAME)]
    if cns != [member]:
        raise ConfigError(str(path), "subject CN", f"{member!r}", cns)
    return cert


def credentials(root: str | os.PathLike[str], member: str) -> Credentials:
    """A member's TLS files, all checked (:func:`check_certificate`, key present and 0600)."""
    root = pathlib.Path(root)
    check_certificate(root, member)
    key = root / member / KEY
    _private(key, "TLS private key")
    return Credentials(member, root / CA_CERT, root / member / CERT, key)


def signer(root: str | os.PathLike[str], member: str, clock_us: Callable[[], int]) -> Signer:
    """The member's :class:`comms.auth.Signer` from its key file (checked as :func:`credentials` does)."""
    root = pathlib.Path(root)
    check_certificate(root, member)
    if member in ED25519_MEMBERS:
        path = root / member / ED_KEY
        try:
            key = serialization.load_pem_private_key(_private(path, "signing key"), password=None)
        except ValueError as exc:
            raise ConfigError(str(path), "signing key", "a PEM Ed25519 private key", str(exc)) from None
        if not isinstance(key, Ed25519PrivateKey):
            raise ConfigError(str(path), "signing key", "an Ed25519 private key", type(key).__name__)
        return Signer(member, key, clock_us)
    return Signer(member, _hmac_secret(root / member / HMAC_KEY), clock_us)


def _hmac_secret(path: pathlib.Path) -> bytes:
    raw = _private(path, "signing key")
    try:
        secret = bytes.fromhex(raw.decode("ascii").strip())
    except (UnicodeDecodeError, ValueError):
        secret = b""
    if len(secret) < 16:
        raise ConfigError(str(path), "signing key", "at least 32 hex digits (an HMAC secret)")
    return secret


def verifier(root: str | os.PathLike[str], senders: Iterable[str], **kw: int) -> Verifier:
    """A :class:`comms.auth.Verifier` trusting ``senders`` whose certificates are valid and not revoked.

    A revoked or expired sender is left out (its messages are then ``unknown_sender``); a missing key
    file is an error.

    Parameters
    ----------
    root : path
        The key directory.
    senders : iterable of str
        Member ids this receiver verifies (the cars it hears, the remote).
    **kw
        :class:`comms.auth.Verifier` windows [us].
    """
    root = pathlib.Path(root)
    keys: dict[str, bytes | Ed25519PublicKey] = {}
    for member in senders:
        try:
            check_certificate(root, member)
        except ConfigError as exc:
            if exc.field in ("serial", "validity"):
                continue
            raise
        if member in ED25519_MEMBERS:
            path = _need(root / member / ED_PUB, "signing public key")
            pub = serialization.load_pem_public_key(path.read_bytes())
            if not isinstance(pub, Ed25519PublicKey):
                raise ConfigError(str(path), "signing public key", "an Ed25519 public key", type(pub).__name__)
            keys[member] = pub
        else:
            keys[member] = _hmac_secret(root / member / HMAC_KEY)
    return Verifier(keys, **kw)
