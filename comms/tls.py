"""Transport security for Zenoh: mutual TLS on every link, and an access-control list from the fleet's graph.

Pure functions build the config fragment; :func:`secure` applies it to a
:class:`comms.session.ZenohConfig` (through its ``extra`` settings, so the session code is unchanged):

- ``transport/link/tls``: the fleet CA as the root, the member's certificate and key on both the
  listening and the connecting side, ``enable_mtls`` so a listener refuses a peer without a
  certificate of that CA; every ``tcp/`` endpoint becomes ``tls/``.
- ``access_control``: default deny, one subject per member matched by its certificate's CN
  (:func:`comms.auth.member_id`), and rules from :func:`rights`. Ingress is the boundary (what a
  member may send this process); egress lets this process give a member only what it may read.

A revoked member has no subject, so with default deny it may do nothing, even over a TLS link its
still-valid certificate opened (Zenoh's TLS reads no revocation list).
"""
from __future__ import annotations

import dataclasses
from collections.abc import Iterable, Mapping
from dataclasses import dataclass
from typing import Any

from comms import messages as msg
from comms.auth import member_id
from comms.keystore import Credentials
from comms.session import ZenohConfig

#: Every message type Zenoh's ACL knows (``DEFAULT_CONFIG.json5``, eclipse-zenoh 1.x).
ACL_MESSAGES = ("put", "delete", "declare_subscriber", "query", "reply", "declare_queryable",
                "liveliness_token", "liveliness_query", "declare_liveliness_subscriber")


@dataclass(frozen=True)
class Rights:
    """What one member may do on a fleet's keys.

    Parameters
    ----------
    put : tuple of str
        Key expressions it may put on.
    subscribe : tuple of str
        Key expressions it may subscribe to.
    token : str or None
        Its liveliness token's key.
    """

    put: tuple[str, ...] = ()
    subscribe: tuple[str, ...] = ()
    token: str | None = None


def command_wildcard(fleet: str) -> str:
    """``dualbeacon/<fleet>/command/**``: fleet commands, reserved for the remote."""
    return f"{msg.reference_key(fleet).rsplit('/', 1)[0]}/command/**"


def rights(fleet: str, hears: Mapping[str, Iterable[str]], reference_to: Iterable[str]) -> dict[str, Rights]:
    """Every member's rights, from the scenario's graph.

    A car puts only its own beacon and telemetry and holds only its own token; it subscribes to the
    beacons of the cars it hears, to the reference when it is in ``reference_to``, and to the commands to
    it and to all (it answers on its ``ack`` key, which the remote subscribes to).
    Only the remote puts the reference and commands; the plant puts its truth; the recorder only
    subscribes (to everything of the fleet); a ``zenohd`` router forwards everything of the fleet.
    Everyone may watch the fleet's liveliness tokens.

    Parameters
    ----------
    fleet : str
        Fleet name.
    hears : mapping of str to iterable of str
        Robot id -> the robot ids it hears (:func:`base.topology.hears`).
    reference_to : iterable of str
        Robots that hear the reference.

    Returns
    -------
    dict of str to Rights
        Member id -> its rights.
    """
    ref_to = set(reference_to)
    out: dict[str, Rights] = {}
    for robot, heard in hears.items():
        sub = [msg.beacon_key(fleet, h) for h in heard]
        if robot in ref_to:
            sub += [msg.reference_key(fleet)]
        # every car hears the commands to it and to all, and answers on its own ack key
        sub += [msg.command_key(fleet, robot), msg.command_key(fleet, msg.ALL)]
        out[member_id("car", robot)] = Rights(put=(msg.beacon_key(fleet, robot), msg.telemetry_key(fleet, robot),
                                                   msg.ack_key(fleet, robot)),
                                              subscribe=tuple(sub), token=msg.alive_key(fleet, robot))
    out["remote"] = Rights(put=(msg.reference_key(fleet), command_wildcard(fleet)), subscribe=(msg.ack_wildcard(fleet),),
                           token=msg.alive_key(fleet, "remote"))
    out["plant"] = Rights(put=(msg.plant_key(fleet),), token=msg.alive_key(fleet, "plant"))
    out["recorder"] = Rights(subscribe=(msg.fleet_wildcard(fleet),), token=msg.alive_key(fleet, "recorder"))
    # a zenohd forwards every member's traffic, so whoever it links to lets it through on the fleet's keys;
    # the router's own ACL judges each member at its ingress, and the tags hold end to end beyond it
    out["router"] = Rights(put=(msg.fleet_wildcard(fleet),), subscribe=(msg.fleet_wildcard(fleet),),
                           token=msg.alive_wildcard(fleet))
    return out


def acl(fleet: str, members: Mapping[str, Rights], revoked: Iterable[str] = ()) -> dict[str, Any]:
    """The ``access_control`` block: default deny, a subject per member not revoked, its rules.

    Parameters
    ----------
    fleet : str
        Fleet name (liveliness and egress rules cover ``dualbeacon/<fleet>/**``).
    members : mapping of str to Rights
        :func:`rights`.
    revoked : iterable of str
        Member ids left out (they get no permission at all).
    """
    gone = set(revoked)
    alive = [msg.alive_wildcard(fleet)]
    rules: list[dict[str, Any]] = []
    subjects: list[dict[str, Any]] = []
    policies: list[dict[str, Any]] = []

    def rule(rid: str, flow: str, messages: list[str], keys: Iterable[str]) -> str | None:
        keys = list(keys)
        if not keys:
            return None
        rules.append({"id": rid, "flows": [flow], "permission": "allow", "messages": messages, "key_exprs": keys})
        return rid

    for m, r in members.items():
        if m in gone:
            continue
        ids = [
            # what this member may send here
            rule(f"{m}-in-put", "ingress", ["put", "delete"], r.put),
            rule(f"{m}-in-sub", "ingress", ["declare_subscriber"], r.subscribe),
            rule(f"{m}-in-token", "ingress", ["liveliness_token"], [r.token] if r.token else []),
            rule(f"{m}-in-watch", "ingress", ["declare_liveliness_subscriber", "liveliness_query"], alive),
            # what this process may send that member: data only on what it may read, and the
            # declarations and tokens of the fleet (they carry no data, and the member's own
            # ingress rules judge them)
            rule(f"{m}-out-data", "egress", ["put", "delete"], r.subscribe),
            rule(f"{m}-out-decl", "egress", ["declare_subscriber", "liveliness_token",
                                             "declare_liveliness_subscriber", "liveliness_query"],
                 [msg.fleet_wildcard(fleet)]),
        ]
        subjects.append({"id": m, "cert_common_names": [m]})
        policies.append({"id": f"{m}-policy", "rules": [i for i in ids if i], "subjects": [m]})
    return {"enabled": True, "default_permission": "deny", "rules": rules, "subjects": subjects,
            "policies": policies}


def tls_settings(creds: Credentials, verify_name_on_connect: bool = True) -> dict[str, Any]:
    """The ``transport/link/tls`` settings of one member (paths as strings).

    Parameters
    ----------
    creds : Credentials
        From :func:`comms.keystore.credentials` (already checked).
    verify_name_on_connect : bool
        Check that the listener's certificate names the address dialled (its subjectAltName IPs).
        False trusts any certificate of the fleet CA, e.g. on a DHCP network.
    """
    base = "transport/link/tls"
    return {f"{base}/root_ca_certificate": str(creds.ca), f"{base}/listen_certificate": str(creds.cert),
            f"{base}/listen_private_key": str(creds.key), f"{base}/connect_certificate": str(creds.cert),
            f"{base}/connect_private_key": str(creds.key), f"{base}/enable_mtls": True,
            f"{base}/verify_name_on_connect": bool(verify_name_on_connect)}


def tls_endpoint(ep: str) -> str:
    """``tcp/host:port`` -> ``tls/host:port`` (other protocols unchanged)."""
    return "tls/" + ep[4:] if ep.startswith("tcp/") else ep


def secure(cfg: ZenohConfig, creds: Credentials, access_control: dict[str, Any] | None,
           verify_name_on_connect: bool = True) -> ZenohConfig:
    """``cfg`` with every TCP endpoint on TLS, mutual authentication, and the ACL.

    Parameters
    ----------
    cfg : ZenohConfig
        The plain config.
    creds : Credentials
        This member's checked files.
    access_control : dict or None
        :func:`acl` (None: TLS only).
    verify_name_on_connect : bool
        See :func:`tls_settings`.
    """
    extra = dict(cfg.extra)
    extra.update(tls_settings(creds, verify_name_on_connect))
    if access_control is not None:
        extra["access_control"] = access_control
    return dataclasses.replace(cfg, listen=[tls_endpoint(e) for e in cfg.listen],
                               connect=[tls_endpoint(e) for e in cfg.connect], extra=extra)
