"""One process's security from the command line: ``--keys DIR`` or ``--insecure``, and what they give.

Each process (firmware, remote, plant, recorder) adds :func:`add_arguments` to its parser and calls
:func:`for_member`; with keys it gets a :class:`Security` that turns its Zenoh config into mutual TLS
with the scenario's ACL (:meth:`Security.apply`) and a :class:`comms.auth.Guard` that signs what it
puts and verifies what it hears. Every key file is checked here, before any session opens.
"""
from __future__ import annotations

import argparse
import sys
from collections.abc import Iterable, Mapping
from dataclasses import dataclass
from typing import Any

from comms import auth, keystore, tls
from comms.session import ZenohConfig


def add_arguments(parser: argparse.ArgumentParser) -> None:
    """``--keys DIR`` and ``--insecure``."""
    g = parser.add_mutually_exclusive_group()
    g.add_argument("--keys", default=None, metavar="DIR",
                   help="fleet key directory (dualbeacon keys init): mutual TLS, the ACL, signed messages")
    g.add_argument("--insecure", action="store_true",
                   help="no TLS, no ACL, no signatures: anyone on the network can drive the fleet")


@dataclass(frozen=True)
class Security:
    """A member's checked credentials, the fleet's ACL, and its guard."""

    member: str
    creds: keystore.Credentials
    access_control: dict[str, Any]
    guard: auth.Guard

    def apply(self, cfg: ZenohConfig) -> ZenohConfig:
        """``cfg`` on mutual TLS with the ACL (:func:`comms.tls.secure`)."""
        return tls.secure(cfg, self.creds, self.access_control)


def insecure_reason(args: argparse.Namespace, sc: Any) -> str | None:
    """Why this process runs unsecured (``--insecure``, the scenario's ``security: {insecure: true}``, no
    ``--keys``), or None when it has keys.

    Raises
    ------
    ConfigError
        ``--keys DIR`` given while the scenario says ``security: {insecure: true}`` (one of them is a mistake).
    """
    from base.errors import ConfigError

    keys, scen = getattr(args, "keys", None), bool(getattr(getattr(sc, "security", None), "insecure", False))
    if keys and scen:
        raise ConfigError(getattr(sc, "source", "<scenario>"), "security.insecure",
                          "false, or no --keys (the scenario turns security off, the command line gives keys)", True)
    if scen:  # named first: the launcher passes --insecure to its children for it
        return f"security.insecure in {sc.source}"
    if getattr(args, "insecure", False):
        return "--insecure"
    return None if keys else "no --keys DIR"


def for_process(args: argparse.Namespace, sc: Any, member: str, trusts: Iterable[str], signs: bool = True,
                fleet: str | None = None, who: str = "dualbeacon") -> Security | None:
    """:func:`for_member` from a process's ``--keys``/``--insecure`` and its scenario (graph, fleet and
    ``security`` block); None, with the reason on stderr, when it runs unsecured.

    Raises
    ------
    ConfigError
        As :func:`insecure_reason` and :func:`for_member`.
    """
    why = insecure_reason(args, sc)
    return for_member(None if why else args.keys, member, fleet or sc.fleet, sc.topology.hears(sc.robot_ids),
                      sc.topology.reference_to, trusts, signs=signs, who=who, why=why or "")


def for_member(keys_dir: str | None, member: str, fleet: str, hears: Mapping[str, Iterable[str]],
               reference_to: Iterable[str], trusts: Iterable[str], signs: bool = True,
               who: str = "dualbeacon", why: str = "no --keys DIR") -> Security | None:
    """The member's :class:`Security`, or None (and a warning on stderr) without keys.

    Parameters
    ----------
    keys_dir : str or None
        The key directory; None: unsecured.
    member : str
        This process's member id (:func:`comms.auth.member_id`).
    fleet, hears, reference_to
        The scenario's fleet name and graph (:func:`comms.tls.rights`).
    trusts : iterable of str
        Member ids whose messages this process verifies.
    signs : bool
        Whether it signs what it puts (False: a receiver only).
    who : str
        Name for the warning.
    why : str
        Why there are no keys, for the warning.

    Raises
    ------
    ConfigError
        A key file missing, with loose permissions, of another CA, expired, revoked or another member's.
    """
    if keys_dir is None:
        print(f"{who}: INSECURE ({why}): Zenoh links without TLS, ACL or signatures (--keys DIR secures them)",
              file=sys.stderr, flush=True)
        return None
    hears = {r: list(h) for r, h in hears.items()}
    revoked_ids = [m for m in [*(auth.member_id("car", r) for r in hears), "remote", "plant", "recorder", "router"]
                   if is_revoked(keys_dir, m)]
    access = tls.acl(fleet, tls.rights(fleet, hears, reference_to), revoked_ids)
    signer = keystore.signer(keys_dir, member, auth.wall_us) if signs else None
    creds = keystore.credentials(keys_dir, member)
    guard = auth.Guard(signer, keystore.verifier(keys_dir, list(trusts)))
    return Security(member, creds, access, guard)


def is_revoked(keys_dir: str, member: str) -> bool:
    """True for a member whose certificate is here and revoked or expired. A member whose certificate is not
    here keeps its place in the ACL (its CA-signed certificate is its name); so every machine holds every
    member's public ``cert.pem``, and a revocation reaches the ACL."""
    from base.errors import ConfigError

    try:
        keystore.check_certificate(keys_dir, member)
    except ConfigError as exc:
        return exc.field in ("serial", "validity")
    return False


def rejection_fields(link: Any) -> dict[str, float]:
    """Telemetry fields: beacons and references a link has rejected so far, every reason together
    (the reasons are in its ``counters()``). Empty for a link without those counts."""
    validator, refs = getattr(link, "validator", None), getattr(link, "reference_rejected", None)
    if validator is None or refs is None:
        return {}
    return {"rejected_beacons": float(validator.rejected), "rejected_references": float(sum(refs.values()))}
