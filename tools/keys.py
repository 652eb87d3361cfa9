"""``dualbeacon keys``: a fleet's credentials (CA, certificates, signing keys, revocation list).

- ``keys init DIR --scenario S`` (or ``--cars A,B,C``): a fleet CA, and for each car, the remote,
  the recorder and the plant a certificate (CN = member id: ``car-A``, ``remote``, ``recorder``,
  ``plant``; EC P-256; subjectAltName the ``--ip`` addresses) and a signing key
  (:mod:`comms.keystore` has the layout).
- ``keys add DIR MEMBER``: one more member (a new car), signed by the same CA.
- ``keys revoke DIR MEMBER``: puts its certificate in ``crl.pem``; receivers drop its signing key, the
  generated ACL gives it nothing, and its own processes refuse to start.
- ``keys export DIR MEMBER OUT [--scenario S]``: what one machine needs, and nothing more, in a new
  directory to copy to it (docs/security.md, "Keys").
- ``keys zenohd DIR --scenario S --listen EP``: a ``zenohd`` config (JSON, which JSON5 reads) for the
  fleet's router: mutual TLS with the ``router`` certificate and the ACL generated from the graph.

Private keys are written 0600 through ``os.open`` (never readable by others, not even for a moment)
and never printed.
"""
from __future__ import annotations

import argparse
import datetime as dt
import ipaddress
import os
import pathlib
import secrets
from typing import Any

from cryptography import x509
from cryptography.hazmat.primitives import hashes, serialization
from cryptography.hazmat.primitives.asymmetric import ec
from cryptography.hazmat.primitives.asymmetric.ed25519 import Ed25519PrivateKey
from cryptography.x509.oid import NameOID

from base.errors import ConfigError
from comms import keystore as ks
from comms.auth import MEMBER_RE, member_id

#: Members every fleet has besides its cars.
ROLES = ("remote", "recorder", "plant", "router")
DEFAULT_DAYS = 365


def _write(path: pathlib.Path, data: bytes, private: bool) -> None:
    path.parent.mkdir(parents=True, exist_ok=True)
    if private:
        if path.exists():
            path.unlink()
        fd = os.open(path, os.O_WRONLY | os.O_CREAT | os.O_EXCL, 0o600)
        with os.fdopen(fd, "wb") as f:
            f.write(data)
    else:
        path.write_bytes(data)


def _pem_key(key: ec.EllipticCurvePrivateKey | Ed25519PrivateKey) -> bytes:
    return key.private_bytes(serialization.Encoding.PEM, serialization.PrivateFormat.PKCS8,
                             serialization.NoEncryption())


def _name(cn: str) -> x509.Name:
    return x509.Name([x509.NameAttribute(NameOID.ORGANIZATION_NAME, "dualbeacon fleet"),
                      x509.NameAttribute(NameOID.COMMON_NAME, cn)])


def _now() -> dt.datetime:
    return dt.datetime.now(dt.timezone.utc)


def _load_ca(root: pathlib.Path) -> tuple[x509.Certificate, ec.EllipticCurvePrivateKey]:
    ca = x509.load_pem_x509_certificate(ks._need(root / ks.CA_CERT, "CA certificate").read_bytes())
    key = serialization.load_pem_private_key(ks._private(root / ks.CA_KEY, "CA private key"), password=None)
    if not isinstance(key, ec.EllipticCurvePrivateKey):
        raise ConfigError(str(root / ks.CA_KEY), "CA private key", "an EC private key", type(key).__name__)
    return ca, key


def make_ca(root: pathlib.Path, fleet: str, days: int) -> None:
    """Write ``ca.pem``, ``ca.key`` (0600) and an empty ``crl.pem``."""
    key = ec.generate_private_key(ec.SECP256R1())
    name = _name(f"dualbeacon {fleet} CA")
    now = _now()
    cert = (x509.CertificateBuilder().subject_name(name).issuer_name(name).public_key(key.public_key())
            .serial_number(x509.random_serial_number()).not_valid_before(now - dt.timedelta(minutes=5))
            .not_valid_after(now + dt.timedelta(days=days))
            .add_extension(x509.BasicConstraints(ca=True, path_length=0), critical=True)
            .add_extension(x509.KeyUsage(digital_signature=True, key_cert_sign=True, crl_sign=True,
                                         content_commitment=False, key_encipherment=False, data_encipherment=False,
                                         key_agreement=False, encipher_only=False, decipher_only=False), critical=True)
            .add_extension(x509.SubjectKeyIdentifier.from_public_key(key.public_key()), critical=False)
            .sign(key, hashes.SHA256()))
    _write(root / ks.CA_KEY, _pem_key(key), private=True)
    _write(root / ks.CA_CERT, cert.public_bytes(serialization.Encoding.PEM), private=False)
    write_crl(root, [])


def write_crl(root: pathlib.Path, serials: list[int]) -> None:
    """(Re)write ``crl.pem`` with these revoked serials, signed by the CA."""
    ca, key = _load_ca(root)
    now = _now()
    b = (x509.CertificateRevocationListBuilder().issuer_name(ca.subject).last_update(now)
         .next_update(now + dt.timedelta(days=DEFAULT_DAYS)))
    for s in serials:
        b = b.add_revoked_certificate(x509.RevokedCertificateBuilder().serial_number(s).revocation_date(now).build())
    _write(root / ks.CRL, b.sign(key, hashes.SHA256()).public_bytes(serialization.Encoding.PEM), private=False)


def add_member(root: pathlib.Path, member: str, ips: list[str], days: int) -> None:
    """Write ``DIR/<member>/``: certificate, TLS key (0600), signing key (0600).

    Raises
    ------
    ConfigError
        A member id that is not ``car-<id>``, remote, recorder or plant; an IP that is not one.
    """
    if not MEMBER_RE.match(member):
        raise ConfigError(str(root), "member", "car-<robot id (1-16 letters, digits, _)>, remote, recorder, plant or router",
                          member)
    try:
        addrs = [ipaddress.ip_address(i) for i in ips]
    except ValueError as exc:
        raise ConfigError("--ip", "ip", "IP addresses, e.g. 127.0.0.1", str(exc)) from None
    ca, ca_key = _load_ca(root)
    key = ec.generate_private_key(ec.SECP256R1())
    now = _now()
    cert = (x509.CertificateBuilder().subject_name(_name(member)).issuer_name(ca.subject)
            .public_key(key.public_key()).serial_number(x509.random_serial_number())
            .not_valid_before(now - dt.timedelta(minutes=5)).not_valid_after(now + dt.timedelta(days=days))
            .add_extension(x509.BasicConstraints(ca=False, path_length=None), critical=True)
            .add_extension(x509.SubjectAlternativeName([x509.IPAddress(a) for a in addrs]), critical=False)
            .add_extension(x509.ExtendedKeyUsage([x509.oid.ExtendedKeyUsageOID.SERVER_AUTH,
                                                  x509.oid.ExtendedKeyUsageOID.CLIENT_AUTH]), critical=False)
            .add_extension(x509.AuthorityKeyIdentifier.from_issuer_public_key(ca_key.public_key()), critical=False)
            .sign(ca_key, hashes.SHA256()))
    d = root / member
    _write(d / ks.KEY, _pem_key(key), private=True)
    _write(d / ks.CERT, cert.public_bytes(serialization.Encoding.PEM), private=False)
    if member in ks.ED25519_MEMBERS:
        ed = Ed25519PrivateKey.generate()
        _write(d / ks.ED_KEY, _pem_key(ed), private=True)
        _write(d / ks.ED_PUB, ed.public_key().public_bytes(serialization.Encoding.PEM,
                                                            serialization.PublicFormat.SubjectPublicKeyInfo), False)
    elif member != "router":  # a router forwards and signs nothing
        _write(d / ks.HMAC_KEY, (secrets.token_hex(32) + "\n").encode("ascii"), private=True)


def revoke(root: pathlib.Path, member: str) -> int:
    """Add the member's certificate to ``crl.pem``. Returns its serial."""
    cert = x509.load_pem_x509_certificate(ks._need(root / member / ks.CERT, "certificate").read_bytes())
    serials = sorted(ks.revoked_serials(root) | {cert.serial_number})
    write_crl(root, serials)
    return cert.serial_number


def export(root: pathlib.Path, member: str, out: pathlib.Path, hears: list[str]) -> list[pathlib.Path]:
    """Copy what one machine needs into ``out`` (docs/security.md, "Keys"): the CA's certificate, the
    revocation list, every member's public certificate, the member's own directory, and the signing keys of
    those it verifies (a car: the cars in ``hears`` and the remote's public key; the recorder: every car's
    and the remote's). Never ``ca.key`` nor another member's private key. Returns the files written.

    Raises
    ------
    ConfigError
        ``out`` already exists, or a file it needs is missing.
    """
    import shutil

    if out.exists():
        raise ConfigError(str(out), "export", "a directory that does not exist yet", "exists")
    ks.credentials(root, member)  # the member itself is whole and valid
    members = sorted(p.name for p in root.iterdir() if p.is_dir() and MEMBER_RE.match(p.name))
    want = [root / ks.CA_CERT, root / ks.CRL, *(root / m / ks.CERT for m in members),
            *(p for p in (root / member).iterdir() if p.is_file())]
    if member.startswith("car-") or member == "recorder":
        heard = [member_id("car", h) for h in hears] if member != "recorder" else \
            [m for m in members if m.startswith("car-")]
        want += [root / m / ks.HMAC_KEY for m in heard] + [root / "remote" / ks.ED_PUB]
    written = []
    for src in dict.fromkeys(want):
        rel = src.relative_to(root)
        private = src.name in (ks.KEY, ks.HMAC_KEY, ks.ED_KEY)
        data = (ks._private if private else ks._need)(src, rel.as_posix())
        (out / rel).parent.mkdir(parents=True, exist_ok=True, mode=0o700)
        _write(out / rel, data if isinstance(data, bytes) else src.read_bytes(), private)
        written.append(out / rel)
    os.chmod(out, 0o700)
    return written


def router_config(root: pathlib.Path, sc: Any, listen: list[str]) -> dict[str, Any]:
    """A ``zenohd`` config for the fleet's router: ``mode: router``, ``listen`` on ``tls/``, multicast
    scouting off, the ``router`` member's TLS files (checked) and the scenario's ACL.

    Raises
    ------
    ConfigError
        The router's files are missing or bad, or an endpoint is not ``tcp/`` or ``tls/``.
    """
    from comms import tls
    from comms.security import is_revoked

    for ep in listen:
        if not ep.startswith(("tcp/", "tls/")):
            raise ConfigError("--listen", "endpoint", "tls/HOST:PORT (or tcp/, made tls/)", ep)
    creds = ks.credentials(root, "router")
    hears = sc.topology.hears(sc.robot_ids)
    revoked = [m for m in [*(member_id("car", r) for r in hears), *ROLES] if is_revoked(str(root), m)]
    cfg: dict[str, Any] = {"mode": "router", "listen": {"endpoints": [tls.tls_endpoint(e) for e in listen]},
                           "scouting": {"multicast": {"enabled": False}},
                           "access_control": tls.acl(sc.fleet, tls.rights(sc.fleet, hears, sc.topology.reference_to),
                                                     revoked)}
    for path, value in tls.tls_settings(creds).items():
        node = cfg
        *parents, leaf = path.split("/")
        for p in parents:
            node = node.setdefault(p, {})
        node[leaf] = value
    return cfg


def init(root: pathlib.Path, fleet: str, cars: list[str], ips: list[str], days: int = DEFAULT_DAYS) -> list[str]:
    """A new key directory for a fleet. Returns the member ids made.

    Raises
    ------
    ConfigError
        ``root`` already holds a CA (never overwritten), or a bad car id.
    """
    if (root / ks.CA_CERT).exists() or (root / ks.CA_KEY).exists():
        raise ConfigError(str(root / ks.CA_CERT), "CA", "a directory without a fleet CA (refusing to overwrite one)",
                          "exists")
    members = [member_id("car", c) for c in cars] + list(ROLES)
    root.mkdir(parents=True, exist_ok=True)
    os.chmod(root, 0o700)
    make_ca(root, fleet, days)
    for m in members:
        add_member(root, m, ips, days)
    return members


def add_arguments(parser: argparse.ArgumentParser) -> None:
    sub = parser.add_subparsers(dest="keys_command", metavar="ACTION")
    sub.required = True
    i = sub.add_parser("init", help="a fleet CA, and a certificate + signing key for every member")
    i.add_argument("dir", metavar="DIR")
    g = i.add_mutually_exclusive_group(required=True)
    g.add_argument("--scenario", help="scenario YAML: its fleet name and robot ids")
    g.add_argument("--cars", help="comma-separated robot ids, e.g. A,B,C")
    i.add_argument("--fleet", default="fleet0", help="fleet name for the CA's CN (with --cars)")
    for p in [i, a := sub.add_parser("add", help="one more member (car-<id>, remote, recorder, plant, router)")]:
        p.add_argument("--ip", action="append", default=None,
                       help="IP address for the certificates' subjectAltName (repeatable; default 127.0.0.1)")
        p.add_argument("--days", type=int, default=DEFAULT_DAYS, help="validity [days]")
    a.add_argument("dir", metavar="DIR")
    a.add_argument("member", metavar="MEMBER")
    r = sub.add_parser("revoke", help="put one member's certificate in the revocation list")
    r.add_argument("dir", metavar="DIR")
    r.add_argument("member", metavar="MEMBER")
    e = sub.add_parser("export", help="copy what one machine needs (and nothing more) into a new directory")
    e.add_argument("dir", metavar="DIR")
    e.add_argument("member", metavar="MEMBER")
    e.add_argument("out", metavar="OUT")
    e.add_argument("--scenario", help="scenario YAML: whom a car hears (needed for a car)")
    z = sub.add_parser("zenohd", help="print a zenohd config: mutual TLS with the router's certificate, the ACL")
    z.add_argument("dir", metavar="DIR")
    z.add_argument("--scenario", required=True, help="scenario YAML: the fleet and graph the ACL comes from")
    z.add_argument("--listen", action="append", required=True, metavar="ENDPOINT",
                   help="where the router listens, e.g. tls/192.168.1.10:7447 (repeatable)")


def main(args: argparse.Namespace) -> int:
    root = pathlib.Path(args.dir)
    if args.keys_command == "init":
        if args.scenario:
            from base.config import load_scenario

            sc = load_scenario(args.scenario)
            fleet, cars = sc.fleet, sc.robot_ids
        else:
            fleet, cars = args.fleet, [c for c in args.cars.split(",") if c]
        made = init(root, fleet, cars, args.ip or ["127.0.0.1"], args.days)
        print(f"keys: fleet {fleet}: CA and {len(made)} members in {root}: {', '.join(made)}")
    elif args.keys_command == "add":
        if (root / args.member / ks.CERT).exists():
            raise ConfigError(str(root / args.member / ks.CERT), "member", "a member not yet in the fleet", "exists")
        add_member(root, args.member, args.ip or ["127.0.0.1"], args.days)
        print(f"keys: added {args.member} in {root / args.member}")
    elif args.keys_command == "zenohd":
        import json

        from base.config import load_scenario

        print(json.dumps(router_config(root, load_scenario(args.scenario), args.listen), indent=2))
    elif args.keys_command == "export":
        hears: list[str] = []
        if args.member.startswith("car-"):
            if not args.scenario:
                raise ConfigError("command line", "--scenario", "the scenario, for whom car "
                                  f"{args.member[4:]} hears")
            from base.config import load_scenario

            sc = load_scenario(args.scenario)
            hears = sc.topology.hears(sc.robot_ids).get(args.member[4:], [])
        n = len(export(root, args.member, pathlib.Path(args.out), hears))
        print(f"keys: {n} files for {args.member} in {args.out}")
    else:
        serial = revoke(root, args.member)
        print(f"keys: revoked {args.member} (serial {serial:x}) in {root / ks.CRL}")
    return 0


def throwaway(root: pathlib.Path, fleet: str, cars: list[str]) -> pathlib.Path:
    """Keys for one run in ``root`` (made again unless it already holds every member of this fleet)."""
    import shutil

    members = [member_id("car", c) for c in cars] + list(ROLES)
    if (root / ks.CA_CERT).exists():
        try:
            for m in members:
                ks.credentials(root, m)
            return root
        except ConfigError:
            shutil.rmtree(root)
    init(root, fleet, cars, ["127.0.0.1"])
    return root


def check_fleet(root: pathlib.Path, cars: list[str]) -> None:
    """Every file each SITL process will load from ``root``, checked in the launcher before any child starts
    (so a bad key directory is one error naming the file, and no car arms).

    Raises
    ------
    ConfigError
        A missing file, loose permissions, another CA, an expired or revoked certificate of any member.
    """
    members = [member_id("car", c) for c in cars] + [r for r in ROLES if r != "router"]  # a SITL runs no zenohd
    for m in members:
        ks.credentials(root, m)
        if m not in ("plant", "recorder"):  # they sign nothing
            ks.signer(root, m, lambda: 0)
    ks.verifier(root, members)


def security_args(args: argparse.Namespace, sc: Any, out: pathlib.Path) -> list[str]:
    """The launcher's children's security arguments: ``--insecure``, the given ``--keys``, or throwaway keys
    made in ``OUT/keys`` (announced on stdout, so a run says how it was secured). The scenario's
    ``security: {insecure: true}`` is ``--insecure``.

    Raises
    ------
    ConfigError
        ``--keys`` with a scenario that says ``security: {insecure: true}``.
    """
    from comms.security import insecure_reason

    why = insecure_reason(args, sc)
    if why and why != "no --keys DIR":
        print(f"dualbeacon sitl: INSECURE ({why}): Zenoh links without TLS, ACL or signatures", flush=True)
        return ["--insecure"]
    given = getattr(args, "keys", None)
    root = pathlib.Path(given) if given else throwaway(out / "keys", sc.fleet, list(sc.robot_ids))
    if given:
        check_fleet(root, list(sc.robot_ids))
    print(f"dualbeacon sitl: secured: mutual TLS, ACL and signed messages, keys in {root}"
          f"{'' if given else ' (throwaway, made for this run)'}", flush=True)
    return ["--keys", str(root)]
