"""Issue 22 with REAL Zenoh sessions on 127.0.0.1 (peer mode, scouting off, explicit tls/ endpoints):
mutual TLS refuses outsiders, the ACL from the graph denies a car what is not its own, signed
beacons and references cannot be replayed, and key files are checked before anything opens."""
from __future__ import annotations

import os
import pathlib
import time
from collections.abc import Callable, Iterator

import pytest
import zenoh

from base.errors import ConfigError
from comms import auth, keystore, security, tls
from comms import messages as m
from comms.link import BeaconLink
from comms.messages import Beacon, Reference, SafetyMode
from comms.remote import ReferencePublisher
from comms.session import ZenohConfig, free_port, loopback_mesh, open_session
from tools import cli, keys
from tests.sitl_helpers import until

pytestmark = pytest.mark.timeout(60)

FLEET = "sfleet"
CARS = ["A", "B", "C"]
HEARS = {"A": ["B"], "B": ["A", "C"], "C": ["A"]}
REF_TO = ["A"]
LEASE_MS = 1000



@pytest.fixture(scope="module")
def keydir(tmp_path_factory: pytest.TempPathFactory) -> pathlib.Path:
    root = tmp_path_factory.mktemp("keys") / "fleet"
    keys.init(root, FLEET, CARS, ["127.0.0.1"])
    return root


@pytest.fixture(scope="module")
def other_ca(tmp_path_factory: pytest.TempPathFactory) -> pathlib.Path:
    root = tmp_path_factory.mktemp("other") / "fleet"
    keys.init(root, FLEET, CARS, ["127.0.0.1"])  # same names, another CA
    return root


@pytest.fixture
def sessions() -> Iterator[list[zenoh.Session]]:
    made: list[zenoh.Session] = []
    yield made
    for s in reversed(made):
        s.close()


def _acl(revoked: tuple[str, ...] = ()) -> dict:
    return tls.acl(FLEET, tls.rights(FLEET, HEARS, REF_TO), revoked)


def secured(root: pathlib.Path, member: str, cfg: ZenohConfig, acl: dict | None = None) -> ZenohConfig:
    return tls.secure(cfg, keystore.credentials(root, member), _acl() if acl is None else acl)


def _listener(root: pathlib.Path, member: str, sessions: list, **kw: object) -> tuple[zenoh.Session, str]:
    ep = f"tcp/127.0.0.1:{free_port()}"
    s = open_session(secured(root, member, ZenohConfig(listen=[ep], lease_ms=LEASE_MS), **kw))
    sessions.append(s)
    return s, tls.tls_endpoint(ep)


def _collect(session: zenoh.Session, key: str) -> list[bytes]:
    got: list[bytes] = []
    session.declare_subscriber(key, lambda s: got.append(s.payload.to_bytes()))
    return got


def test_fragment_uses_keys_the_installed_zenoh_knows(keydir: pathlib.Path) -> None:
    cfg = secured(keydir, "car-A", ZenohConfig(listen=["tcp/127.0.0.1:1"], connect=["tcp/127.0.0.1:2"]))
    assert cfg.listen == ["tls/127.0.0.1:1"] and cfg.connect == ["tls/127.0.0.1:2"]
    conf = cfg.to_zenoh()  # insert_json5 refuses an unknown path or a malformed ACL
    assert '"enable_mtls":true' in conf.get_json("transport/link/tls").replace(" ", "")
    assert conf.get_json("access_control/default_permission") == '"deny"'


def test_peer_without_certificate_is_refused(keydir: pathlib.Path, sessions: list) -> None:
    car, ep = _listener(keydir, "car-A", sessions)
    got = _collect(car, m.reference_key(FLEET))
    plain = open_session(ZenohConfig(connect=[ep.replace("tls/", "tcp/")]))
    sessions.append(plain)
    no_cert = open_session(ZenohConfig(connect=[ep], extra={
        "transport/link/tls/root_ca_certificate": str(keydir / "ca.pem")}))
    sessions.append(no_cert)
    for _ in range(20):
        plain.put(m.reference_key(FLEET), b"plain")
        no_cert.put(m.reference_key(FLEET), b"nocert")
        time.sleep(0.05)
    assert list(car.info.peers_zid()) == [] and got == []
    # the same listener takes the fleet's remote: the refusal above is the certificate's doing
    remote = open_session(secured(keydir, "remote", ZenohConfig(connect=[ep])))
    sessions.append(remote)
    assert until(lambda: len(list(car.info.peers_zid())) == 1)
    assert until(lambda: (remote.put(m.reference_key(FLEET), b"ok"), b"ok" in got)[1])


def test_certificate_of_another_ca_is_refused(keydir: pathlib.Path, other_ca: pathlib.Path, sessions: list) -> None:
    car, ep = _listener(keydir, "car-A", sessions)
    got = _collect(car, m.reference_key(FLEET))
    impostor = open_session(secured(other_ca, "remote", ZenohConfig(connect=[ep])))
    sessions.append(impostor)
    for _ in range(20):
        impostor.put(m.reference_key(FLEET), b"other-ca")
        time.sleep(0.05)
    assert list(car.info.peers_zid()) == [] and got == []
    assert list(impostor.info.peers_zid()) == []


def test_acl_denies_a_car_the_reference_and_another_cars_beacon(keydir: pathlib.Path, sessions: list) -> None:
    cfgs = loopback_mesh(3, lease_ms=LEASE_MS)
    a, b, c = (open_session(secured(keydir, f"car-{r}", cfg)) for r, cfg in zip(CARS, cfgs))
    sessions.extend([a, b, c])
    everyone = [ep for cfg in cfgs for ep in cfg.listen]
    remote = open_session(secured(keydir, "remote", ZenohConfig(connect=everyone)))
    sessions.append(remote)
    recorder = open_session(secured(keydir, "recorder", ZenohConfig(connect=[*cfgs[0].listen, *cfgs[2].listen])))
    sessions.append(recorder)
    a_ref = _collect(a, m.reference_key(FLEET))
    c_beacon_a = _collect(c, m.beacon_key(FLEET, "A"))
    c_ref = _collect(c, m.reference_key(FLEET))  # C is not in reference_to: may not subscribe
    assert until(lambda: len(list(b.info.peers_zid())) >= 3 and len(list(c.info.peers_zid())) >= 4)
    # a control first: what the ACL allows gets through on these very links
    assert until(lambda: (a.put(m.beacon_key(FLEET, "A"), b"real-A"), b"real-A" in c_beacon_a)[1])
    assert until(lambda: (remote.put(m.reference_key(FLEET), b"real-ref"), b"real-ref" in a_ref)[1])
    for _ in range(20):
        b.put(m.reference_key(FLEET), b"B-as-remote")
        b.put(m.beacon_key(FLEET, "A"), b"B-as-A")
        recorder.put(m.beacon_key(FLEET, "A"), b"recorder-as-A")
        recorder.put(m.reference_key(FLEET), b"recorder-as-remote")
        time.sleep(0.05)
    a.put(m.beacon_key(FLEET, "A"), b"real-A-2")
    remote.put(m.reference_key(FLEET), b"real-ref-2")
    assert until(lambda: b"real-A-2" in c_beacon_a and b"real-ref-2" in a_ref)
    assert b"B-as-remote" not in a_ref and b"B-as-A" not in c_beacon_a
    assert b"recorder-as-A" not in c_beacon_a and b"recorder-as-remote" not in a_ref
    assert c_ref == []


def test_revoked_member_may_do_nothing(keydir: pathlib.Path, tmp_path: pathlib.Path, sessions: list) -> None:
    root = tmp_path / "fleet"
    keys.init(root, FLEET, CARS, ["127.0.0.1"])
    creds_b = keystore.credentials(root, "car-B")  # loaded before the revocation (a car that missed it)
    keys.revoke(root, "car-B")
    with pytest.raises(ConfigError, match=r"car-B/cert\.pem.*revocation list"):
        keystore.credentials(root, "car-B")
    assert "car-B" not in keystore.verifier(root, ["car-B", "car-C"]).keys
    revoked = ("car-B",)
    a, ep = _listener(root, "car-A", sessions, acl=_acl(revoked))
    got = _collect(a, m.beacon_key(FLEET, "B"))
    b = open_session(tls.secure(ZenohConfig(connect=[ep]), creds_b, _acl()))
    sessions.append(b)
    remote = open_session(secured(root, "remote", ZenohConfig(connect=[ep]), acl=_acl(revoked)))
    sessions.append(remote)
    ref = _collect(a, m.reference_key(FLEET))
    assert until(lambda: len(list(a.info.peers_zid())) == 2)  # TLS alone still lets B's certificate in
    for _ in range(20):
        b.put(m.beacon_key(FLEET, "B"), b"revoked")
        time.sleep(0.05)
    assert got == []
    assert until(lambda: (remote.put(m.reference_key(FLEET), b"ok"), b"ok" in ref)[1])


# ----------------------------------------------------------------------------- signed messages


def _guard(root: pathlib.Path, member: str, trusts: list[str]) -> auth.Guard:
    return auth.Guard(keystore.signer(root, member, auth.wall_us), keystore.verifier(root, trusts))


def test_replayed_beacons_and_references_are_rejected_and_counted(keydir: pathlib.Path, sessions: list) -> None:
    """An insider with a fleet certificate (the recorder's, say) and no ACL in its way (e.g. through a
    router) records B's beacons and the remote's references and puts them again; it also forges a
    reference with a huge seq, as in the issue. A rejects and counts each, and keeps following the
    real senders."""
    cfgs = loopback_mesh(2, lease_ms=LEASE_MS)
    a = BeaconLink(secured(keydir, "car-A", cfgs[0], acl={"enabled": False}), FLEET, "A", ["B"], True,
                   beacon_period_s=0.5, guard=_guard(keydir, "car-A", ["car-B", "remote"]))
    b = BeaconLink(secured(keydir, "car-B", cfgs[1], acl={"enabled": False}), FLEET, "B", ["A"], False,
                   beacon_period_s=0.5, guard=_guard(keydir, "car-B", ["car-A"]))
    remote_ep = f"tcp/127.0.0.1:{free_port()}"  # peers do not forward: the spy needs a link to each sender
    remote = ReferencePublisher(secured(keydir, "remote", ZenohConfig(listen=[remote_ep], connect=cfgs[0].listen),
                                acl={"enabled": False}), FLEET, guard=_guard(keydir, "remote", []))
    spy = open_session(secured(keydir, "recorder", ZenohConfig(connect=[*cfgs[0].listen, *cfgs[1].listen, remote_ep]),
                               acl={"enabled": False}))
    try:
        recorded: list[tuple[str, bytes]] = []
        spy.declare_subscriber(m.fleet_wildcard(FLEET), lambda s: recorded.append((str(s.key_expr),
                                                                                   s.payload.to_bytes())))
        seq = 0

        def beacon() -> None:
            nonlocal seq
            b.publish_beacon(Beacon(time.time(), "B", seq, 1.0, 0.5, 1.0, 0.5, SafetyMode.BALANCING))
            seq += 1

        assert until(lambda: (beacon(), remote.send(0.0, 0.5), a.counters()["accepted"] >= 3
                              and a.reference_received() is not None)[2], timeout_s=8.0)
        assert until(lambda: (beacon(), remote.send(0.0, 0.5), any("/beacon/B" in k for k, _ in recorded))[2] and any(k.endswith("/reference")
                                                                                 for k, _ in recorded))
        before = a.counters()
        assert before["rejected"]["replay"] == 0 and before["reference_rejected"]["replay"] == 0
        replays = [(k, p) for k, p in recorded if k.endswith("/beacon/B") or k.endswith("/reference")]
        n_b = sum(k.endswith("/beacon/B") for k, _ in replays)
        n_r = len(replays) - n_b
        for k, p in replays:
            spy.put(k, p)
        forged = m.encode_reference(Reference(time.time(), 10_000_000, 0.0, 1.5))
        spy.put(m.reference_key(FLEET), forged)  # unsigned
        insider = auth.Signer("recorder", bytes(32), auth.wall_us)  # a member's key, but not the remote's
        spy.put(m.reference_key(FLEET), insider.sign(m.reference_key(FLEET), forged))
        assert until(lambda: a.counters()["rejected"]["replay"] >= n_b
                     and a.counters()["reference_rejected"]["replay"] >= n_r
                     and a.counters()["reference_rejected"]["unsigned"] >= 1
                     and a.counters()["reference_rejected"]["unknown_sender"] >= 1)
        after = a.counters()
        assert after["rejected"]["replay"] == n_b and after["reference_rejected"]["replay"] == n_r
        assert a.reference_received()[0].seq < 10_000_000
        tele = security.rejection_fields(a)  # what the firmware puts in its telemetry
        assert tele["rejected_beacons"] >= n_b and tele["rejected_references"] >= n_r + 2
        # the real senders are not locked out
        acc = after["accepted"]
        sent = remote.send(0.0, -0.5)
        beacon()
        assert until(lambda: a.counters()["accepted"] > acc and a.reference_received()[0].seq == sent.seq)
        assert a.reference_received()[0].v_m_s == -0.5
    finally:
        spy.close()
        remote.close()
        b.close()
        a.close()


# ----------------------------------------------------------------------------- key files


def test_key_files_missing_or_with_wrong_permissions_are_named(tmp_path: pathlib.Path) -> None:
    root = tmp_path / "fleet"
    keys.init(root, FLEET, ["A"], ["127.0.0.1"])
    for p in [root / "ca.key", root / "car-A" / "key.pem", root / "car-A" / "hmac.key",
              root / "remote" / "ed25519.key"]:
        assert (os.stat(p).st_mode & 0o777) == 0o600, p
    os.chmod(root / "car-A" / "key.pem", 0o644)
    with pytest.raises(ConfigError, match=r"car-A/key\.pem: field 'permissions'.*chmod 600.*0o644"):
        keystore.credentials(root, "car-A")
    os.chmod(root / "car-A" / "key.pem", 0o600)
    keystore.credentials(root, "car-A")
    (root / "car-A" / "hmac.key").unlink()
    with pytest.raises(ConfigError, match=r"car-A/hmac\.key: field 'signing key'.*missing"):
        keystore.signer(root, "car-A", auth.wall_us)
    with pytest.raises(ConfigError, match=r"car-A/hmac\.key"):
        keystore.verifier(root, ["car-A"])
    (root / "remote" / "cert.pem").unlink()
    with pytest.raises(ConfigError, match=r"remote/cert\.pem: field 'certificate'.*missing"):
        keystore.signer(root, "remote", auth.wall_us)


def test_certificate_of_another_ca_or_member_is_named(keydir: pathlib.Path, other_ca: pathlib.Path,
                                                      tmp_path: pathlib.Path) -> None:
    root = tmp_path / "mixed"
    keys.init(root, FLEET, ["A", "B"], ["127.0.0.1"])
    (root / "car-A" / "cert.pem").write_bytes((other_ca / "car-A" / "cert.pem").read_bytes())
    with pytest.raises(ConfigError, match=r"car-A/cert\.pem: field 'issuer'"):
        keystore.credentials(root, "car-A")
    (root / "car-A" / "cert.pem").write_bytes((root / "car-B" / "cert.pem").read_bytes())
    with pytest.raises(ConfigError, match=r"car-A/cert\.pem: field 'subject CN'.*car-B"):
        keystore.credentials(root, "car-A")


def test_keys_cli_never_prints_a_secret(tmp_path: pathlib.Path, capsys: pytest.CaptureFixture[str]) -> None:
    root = tmp_path / "k"
    assert cli.main(["keys", "init", str(root), "--cars", "A,B"]) == 0
    assert cli.main(["keys", "add", str(root), "car-D", "--ip", "127.0.0.1"]) == 0
    assert cli.main(["keys", "revoke", str(root), "car-D"]) == 0
    assert cli.main(["keys", "init", str(root), "--cars", "A"]) == 2  # never overwrites a CA
    out = capsys.readouterr()
    text = out.out + out.err
    secrets = [(root / mb / "hmac.key").read_text().strip() for mb in ("car-A", "car-B", "car-D")]
    assert "PRIVATE KEY" not in text and not any(s in text for s in secrets)
    assert "refusing to overwrite" in text
    assert sorted(p.name for p in root.iterdir()) == sorted(["ca.key", "ca.pem", "crl.pem", "car-A", "car-B",
                                                            "car-D", "plant", "recorder", "remote", "router"])
    assert len(keystore.revoked_serials(root)) == 1


def test_process_security_from_the_command_line(tmp_path: pathlib.Path, capsys: pytest.CaptureFixture[str]) -> None:
    hears = {"A": ["B"], "B": ["A"]}
    assert security.for_member(None, "car-A", FLEET, hears, ["A"], ["car-B"], who="firmware A") is None
    assert "firmware A: INSECURE" in capsys.readouterr().err
    root = keys.throwaway(tmp_path / "keys", FLEET, ["A", "B"])
    ca = (root / "ca.pem").read_bytes()
    assert keys.throwaway(tmp_path / "keys", FLEET, ["A", "B"]) == root and (root / "ca.pem").read_bytes() == ca
    keys.throwaway(tmp_path / "keys", FLEET, ["A", "B", "C"])  # another fleet: made again
    assert (root / "ca.pem").read_bytes() != ca and (root / "car-C" / "cert.pem").exists()
    keys.revoke(root, "car-B")
    sec = security.for_member(str(root), "car-A", FLEET, hears, ["A"], ["car-B", "remote"])
    assert sec is not None and sec.guard.signer.sender == "car-A"
    assert sorted(sec.guard.verifier.keys) == ["remote"]  # B revoked
    assert {s_["id"] for s_ in sec.access_control["subjects"]} == {"car-A", "remote", "plant", "recorder", "router"}
    cfg = sec.apply(ZenohConfig(listen=["tcp/127.0.0.1:7000"]))
    assert cfg.listen == ["tls/127.0.0.1:7000"] and cfg.extra["access_control"]["default_permission"] == "deny"
    os.chmod(root / "car-A" / "hmac.key", 0o640)
    with pytest.raises(ConfigError, match=r"car-A/hmac\.key: field 'permissions'"):
        security.for_member(str(root), "car-A", FLEET, hears, ["A"], ["remote"])


def test_expired_certificate_is_named(keydir: pathlib.Path) -> None:
    import datetime as dt

    later = dt.datetime.now(dt.timezone.utc) + dt.timedelta(days=keys.DEFAULT_DAYS + 1)
    with pytest.raises(ConfigError, match=r"car-A/cert\.pem: field 'validity': expected a certificate valid now"):
        keystore.check_certificate(keydir, "car-A", now=later)
    keystore.check_certificate(keydir, "car-A")


def test_export_gives_a_car_what_it_needs_and_nothing_more(tmp_path: pathlib.Path) -> None:
    root = tmp_path / "fleet"
    keys.init(root, FLEET, CARS, ["127.0.0.1"])
    sc = tmp_path / "sc.yaml"
    sc.write_text((pathlib.Path(__file__).parent.parent / "scenarios" / "paper" / "first_order_directed.yaml")
                  .read_text())
    from base.config import load_scenario

    s_ = load_scenario(str(sc))
    hears = s_.topology.hears(s_.robot_ids)
    car = next(r for r in s_.robot_ids if len(hears[r]) < len(s_.robot_ids) - 1)  # one that does not hear all
    out = tmp_path / "bundle"
    assert cli.main(["keys", "export", str(root), f"car-{car}", str(out), "--scenario", str(sc)]) == 0
    files = {p.relative_to(out).as_posix() for p in out.rglob("*") if p.is_file()}
    assert "ca.key" not in files and "remote/ed25519.key" not in files and "remote/key.pem" not in files
    assert {f"car-{car}/key.pem", f"car-{car}/hmac.key", "remote/ed25519.pub", "crl.pem", "ca.pem"} <= files
    assert {f"{m}/cert.pem" for m in ["car-A", "car-B", "car-C", "remote", "plant", "recorder"]} <= files
    not_heard = [r for r in s_.robot_ids if r != car and r not in hears[car]]
    assert not_heard and all(f"car-{r}/hmac.key" not in files for r in not_heard)
    for p in out.rglob("*"):
        if p.name in ("key.pem", "hmac.key"):
            assert (p.stat().st_mode & 0o777) == 0o600, p
    # the bundle alone runs the car: credentials, signer, verifier of whom it hears and of the remote
    trusts = [f"car-{h}" for h in hears[car]] + ["remote"]
    sec = security.for_member(str(out), f"car-{car}", s_.fleet, hears, s_.topology.reference_to, trusts)
    assert sec is not None and sorted(sec.guard.verifier.keys) == sorted(trusts)
    assert {x["id"] for x in sec.access_control["subjects"]} == {"car-A", "car-B", "car-C", "remote", "plant",
                                                                 "recorder", "router"}


def _cli(*argv: str, timeout_s: float = 120) -> "subprocess.CompletedProcess[str]":
    import subprocess
    import sys

    return subprocess.run([sys.executable, "-m", "tools.cli", *argv], capture_output=True, text=True,
                          timeout=timeout_s, cwd=pathlib.Path(__file__).resolve().parent.parent)


def _spoil(root: pathlib.Path, how: str, other_ca: pathlib.Path) -> str:
    """Spoil car A's credentials one way; returns the file the error must name."""
    if how == "wrong CA":
        (root / "car-A" / "cert.pem").write_bytes((other_ca / "car-A" / "cert.pem").read_bytes())
        return r"car-A/cert\.pem: field 'issuer'"
    if how == "expired":
        keys.add_member(root, "car-A", ["127.0.0.1"], days=0)  # valid until the moment it was made
        time.sleep(1.1)
        return r"car-A/cert\.pem: field 'validity'"
    if how == "revoked":
        keys.revoke(root, "car-A")
        return r"car-A/cert\.pem: field 'serial'.*revoked"
    if how == "missing key":
        (root / "car-A" / "key.pem").unlink()
        return r"car-A/key\.pem: field 'TLS private key'.*missing"
    os.chmod(root / "car-A" / "hmac.key", 0o644)
    return r"car-A/hmac\.key: field 'permissions'.*chmod 600"


BAD_KEYS = ["wrong CA", "expired", "revoked", "missing key", "permissions"]


@pytest.mark.parametrize("how", BAD_KEYS)
def test_dualbeacon_firmware_with_bad_keys_stops_before_arming(how: str, tmp_path: pathlib.Path,
                                                               other_ca: pathlib.Path) -> None:
    """The real ``dualbeacon firmware --keys DIR --arm``: one error naming the file, exit 2, never armed."""
    import re

    from tests.sitl_helpers import one_car

    root = tmp_path / "fleet"
    keys.init(root, FLEET, ["A"], ["127.0.0.1"])
    want = _spoil(root, how, other_ca)
    r = _cli("firmware", "--scenario", str(one_car(tmp_path, "bad_keys")), "--robot", "A", "--arm",
             "--bus", f"virtual:bad_keys_{os.getpid()}", "--keys", str(root), "--duration", "1")
    assert r.returncode == 2, (r.returncode, r.stderr[-800:])
    assert re.search(want, r.stderr), r.stderr[-800:]
    assert "Traceback" not in r.stderr and "BALANCING" not in r.stdout + r.stderr, r.stderr[-800:]


@pytest.mark.parametrize("how", ["expired", "permissions"])
def test_dualbeacon_sitl_with_bad_keys_starts_no_child(how: str, tmp_path: pathlib.Path,
                                                       other_ca: pathlib.Path) -> None:
    """``dualbeacon sitl --keys DIR`` checks every member's files in the launcher: no child starts."""
    import re

    from tests.sitl_helpers import one_car

    root = tmp_path / "fleet"
    keys.init(root, FLEET, ["A"], ["127.0.0.1"])
    want = _spoil(root, how, other_ca)
    out = tmp_path / "run"
    r = _cli("sitl", str(one_car(tmp_path, "bad_keys", fleet=FLEET)), "--out", str(out), "--keys", str(root),
             "--duration", "1")
    assert r.returncode == 2, (r.returncode, r.stdout[-500:], r.stderr[-800:])
    assert re.search(want, r.stderr), r.stderr[-800:]
    assert not list((out / "logs").glob("firmware-*.log")) if (out / "logs").exists() else True
    assert not (out / "run.mcap").exists()


def test_scenario_key_turns_security_off(tmp_path: pathlib.Path, capsys: pytest.CaptureFixture[str]) -> None:
    """``security: {insecure: true}`` is ``--insecure`` (said at start), validated, and clashes with --keys."""
    import argparse

    from base.config import load_scenario
    from tests.sitl_helpers import one_car

    sc = load_scenario(one_car(tmp_path, "off", security={"insecure": True}))
    assert sc.security.insecure and not load_scenario(one_car(tmp_path, "on")).security.insecure
    with pytest.raises(ConfigError, match=r"field 'security.insecure': expected true or false"):
        load_scenario(one_car(tmp_path, "bad", security={"insecure": "yes"}))
    with pytest.raises(ConfigError, match=r"field 'security.tls'"):
        load_scenario(one_car(tmp_path, "bad2", security={"tls": False}))
    ns = argparse.Namespace(keys=None, insecure=False)
    assert security.for_process(ns, sc, "car-A", [], who="firmware A") is None
    assert "firmware A: INSECURE (security.insecure in" in capsys.readouterr().err
    assert keys.security_args(ns, sc, tmp_path / "out") == ["--insecure"]
    assert "dualbeacon sitl: INSECURE (security.insecure in" in capsys.readouterr().out
    assert not (tmp_path / "out" / "keys").exists()
    with pytest.raises(ConfigError, match=r"field 'security.insecure'.*no --keys"):
        security.for_process(argparse.Namespace(keys=str(tmp_path), insecure=False), sc, "car-A", [])


def test_recorder_logs_rejections_and_tags_that_resim_verifies(keydir: pathlib.Path, tmp_path: pathlib.Path) -> None:
    """A real MCAP file from the recorder: verified beacons and references carry their trailer, what was refused
    is on ``/zenoh/rejected`` with reason and claimed sender, ``dualbeacon report``'s security line counts it,
    and the tag check verifies the log with the keys and catches an edited value."""
    import json as _json

    from mcap.reader import make_reader

    from tools import schemas
    from tools.mcaplog import AsyncMcapLog
    from tools.recorder.recorder import Recorder
    from tools.report import security_line
    from tools.resim.tags import check_tags

    path = tmp_path / "run.mcap"
    log = AsyncMcapLog(path)
    log.metadata("recording", {"fleet": FLEET})
    log.metadata("security", {"secured": "true", "keys": str(keydir), "insecure_because": ""})
    rec = Recorder(log, robots={1: "A", 2: "B"})
    rec.guard = auth.Guard(None, keystore.verifier(keydir, ["car-A", "car-B", "remote"]))
    sign_a = keystore.signer(keydir, "car-A", auth.wall_us)
    sign_b = keystore.signer(keydir, "car-B", auth.wall_us)
    sign_r = keystore.signer(keydir, "remote", auth.wall_us)
    ka, kr = m.beacon_key(FLEET, "A"), m.reference_key(FLEET)
    good = []
    for i in range(5):
        p = sign_a.sign(ka, m.encode_beacon(Beacon(time.time(), "A", i, 0.1 * i, 0.5, 0.1 * i, 0.5,
                                                   SafetyMode.BALANCING)))
        rec.on_zenoh(ka, p)
        good.append(p)
        rec.on_zenoh(kr, sign_r.sign(kr, m.encode_reference(Reference(time.time(), i, 0.0, 0.5))))
    rec.on_zenoh(ka, good[1])                                                       # replay
    rec.on_zenoh(ka, sign_b.sign(ka, m.encode_beacon(Beacon(time.time(), "A", 9, 0, 0, 0, 0,
                                                            SafetyMode.BALANCING))))  # B signing A's beacon
    rec.on_zenoh(kr, m.encode_reference(Reference(time.time(), 10_000_000, 0.0, 1.5)))  # unsigned
    rec.finish()
    log.close()

    with path.open("rb") as f:
        msgs = [(ch.topic, _json.loads(x.data)) for _s, ch, x in make_reader(f).iter_messages()]
    rejected = [d for t, d in msgs if t == "/zenoh/rejected"]
    assert [(d["reason"], d["sender_claimed"]) for d in rejected] == [
        ("replay", "car-A"), ("key_mismatch", "car-B"), ("unsigned", "")], rejected
    assert rejected[-1]["rejected_total"] == 3 and rejected[-1]["key"] == kr
    beacons = [d for t, d in msgs if t == "/robot/A/beacon"]
    assert len(beacons) == 5 and all(len(base64_decode(d["signed_trailer_b64"])) == 37 for d in beacons)
    line = security_line(str(path))
    assert line is not None and line.startswith("security: secured"), line
    assert "3 {'key_mismatch': 1, 'replay': 1, 'unsigned': 1}" in line and "'car-B': 1" in line, line

    tags = check_tags(str(path), str(keydir))
    assert (tags.verified, tags.failed, tags.untagged) == (10, {}, 0), tags
    assert "10 verified" in tags.text()
    other = tmp_path / "other_keys"
    keys.init(other, FLEET, ["A", "B"], ["127.0.0.1"])
    assert check_tags(str(path), str(other)).failed == {"bad_tag": 10}      # another fleet's keys
    assert check_tags(str(path), "").unchecked == 10

    # a log whose value was edited after the run: its tag no longer verifies
    edited = tmp_path / "edited.mcap"
    out = AsyncMcapLog(edited)
    out.metadata("recording", {"fleet": FLEET})
    out.add_channel("/robot/A/beacon", *schemas.beacon())
    for d in beacons:
        out.write("/robot/A/beacon", int(d["timestamp_s"] * 1e9), {**d, "v_m_s": 1.5} if d["seq"] == 3 else d)
    out.close()
    bad = check_tags(str(edited), str(keydir))
    assert bad.verified == 4 and bad.failed == {"bad_tag": 1}, bad
    assert not bad.ok() and "FAILED 1" in bad.text() and "/robot/A/beacon" in bad.first_failure

    # an unsecured run: the report says why, and resim finds no tags
    plain = tmp_path / "insecure.mcap"
    out = AsyncMcapLog(plain)
    out.metadata("recording", {"fleet": FLEET})
    out.metadata("security", {"secured": "false", "keys": "", "insecure_because": "security.insecure in s.yaml"})
    out.add_channel("/robot/A/beacon", *schemas.beacon())
    out.write("/robot/A/beacon", 1, {k: v for k, v in beacons[0].items() if k != "signed_trailer_b64"})
    out.close()
    assert security_line(str(plain)) == ("security: INSECURE (security.insecure in s.yaml); Zenoh messages the "
                                         "recorder rejected: none")
    none = check_tags(str(plain), str(keydir))
    assert none.ok() and none.untagged == 1 and "none logged" in none.text()


def base64_decode(s: str) -> bytes:
    import base64

    return base64.b64decode(s)


def test_zenohd_style_router_forwards_members_and_applies_the_acl(keydir: pathlib.Path, sessions: list,
                                                                  tmp_path: pathlib.Path,
                                                                  capsys: pytest.CaptureFixture[str]) -> None:
    """A session in ``mode: router`` from ``dualbeacon keys zenohd``'s config (mutual TLS, the router's
    certificate, the generated ACL); cars and the recorder as clients of it, no link between them: car A's
    signed beacon reaches B and the recorder through it; car B's certificate putting A's beacon or the
    reference is denied at the router; a client with another CA's certificate gets no session."""
    import json as _json
    from tests.sitl_helpers import write_scenario

    from base.config import load_scenario

    sc = load_scenario(write_scenario(tmp_path, "first_order_directed", "routed", fleet=FLEET,
                                      robots=[{"id": r, "offset": 2.0 * i, "x0": 0.0} for i, r in enumerate(CARS)],
                                      topology={"directed": True, "edges": [["A", "B"], ["B", "C"], ["A", "C"]],
                                                "reference_to": ["A"]}))
    ep = f"tcp/127.0.0.1:{free_port()}"
    cfg = keys.router_config(keydir, sc, [ep])
    assert cfg["mode"] == "router" and cfg["listen"]["endpoints"] == [tls.tls_endpoint(ep)]
    assert cfg["transport"]["link"]["tls"]["enable_mtls"] is True
    assert {s_["id"] for s_ in cfg["access_control"]["subjects"]} >= {"car-A", "car-B", "remote", "router"}
    sc_path = tmp_path / "routed.yaml"
    assert cli.main(["keys", "zenohd", str(keydir), "--scenario", str(sc_path), "--listen", ep]) == 0
    assert _json.loads(capsys.readouterr().out) == cfg  # what `keys zenohd` prints
    t = "transport/link/tls"
    extra = {f"{t}/{k}": v for k, v in cfg["transport"]["link"]["tls"].items()}
    extra["access_control"] = cfg["access_control"]
    router = open_session(ZenohConfig(mode="router", listen=cfg["listen"]["endpoints"], lease_ms=LEASE_MS, extra=extra))
    sessions.append(router)
    hears = sc.topology.hears(sc.robot_ids)
    assert "A" in hears["B"] and "B" not in hears["A"]

    def client(member: str, root: pathlib.Path = keydir) -> zenoh.Session:
        s = open_session(tls.secure(ZenohConfig(mode="client", connect=cfg["listen"]["endpoints"], lease_ms=LEASE_MS),
                                    keystore.credentials(root, member), None))
        sessions.append(s)
        return s

    car_a, car_b, rec, remote = client("car-A"), client("car-B"), client("recorder"), client("remote")
    at_b, at_rec = _collect(car_b, m.beacon_key(FLEET, "A")), _collect(rec, m.fleet_wildcard(FLEET))
    ref_at_a = _collect(car_a, m.reference_key(FLEET))
    sign_a = keystore.signer(keydir, "car-A", auth.wall_us)
    verify_b = auth.Guard(None, keystore.verifier(keydir, ["car-A"]))
    ka = m.beacon_key(FLEET, "A")

    def beacon_a() -> None:
        car_a.put(ka, sign_a.sign(ka, m.encode_beacon(Beacon(time.time(), "A", 1, 0, 0, 0, 0, SafetyMode.BALANCING))))

    assert until(lambda: (beacon_a(), remote.put(m.reference_key(FLEET), b"the remote's"),
                          len(at_b) > 0 and len(at_rec) > 0 and len(ref_at_a) > 0)[2], 8.0), \
        "nothing came through the router"
    assert m.decode_beacon(verify_b.open(ka, at_b[-1]), ka).robot_id == "A"   # the tag holds through the router
    n_rec, n_ref = len(at_rec), len(ref_at_a)
    forged = m.encode_reference(Reference(time.time(), 10_000_000, 0.0, 1.5))
    for _ in range(20):
        car_b.put(ka, b"forged by B")
        car_b.put(m.reference_key(FLEET), forged)
        time.sleep(0.01)
    time.sleep(0.5)
    # (car B's own subscriber hears its own puts locally: the router's side is what counts)
    assert b"forged by B" not in at_rec[n_rec:], "the router let car B put A's beacon"
    assert forged not in at_rec[n_rec:] and forged not in ref_at_a[n_ref:], "the router let car B put the reference"
    assert until(lambda: (car_b.put(m.beacon_key(FLEET, "B"), b"B's own"), b"B's own" in at_rec)[1]), \
        "car B's own beacon did not pass the router: the denials above prove nothing"
    other = tmp_path / "other"
    keys.init(other, FLEET, ["A"], ["127.0.0.1"])
    with pytest.raises(Exception):
        client("car-A", other)  # another CA's certificate: the router refuses the session


def test_sitl_of_an_insecure_scenario_says_so_and_logs_it(tmp_path: pathlib.Path) -> None:
    """The real ``dualbeacon sitl`` (lockstep, one car) of a scenario with ``security: {insecure: true}``: it says
    so on its first lines, makes no keys, every child runs unsecured, and the log's metadata and report say why."""
    from tests.sitl_helpers import mcap_metadata, one_car
    from tools.report import security_line

    sc = one_car(tmp_path, "insecure_run", security={"insecure": True})
    out = tmp_path / "run"
    r = _cli("sitl", str(sc), "--out", str(out), "--lockstep", "--duration", "1", "--no-figures", timeout_s=300)
    assert r.returncode == 0, (r.stdout[-1500:], r.stderr[-1500:])
    assert f"dualbeacon sitl: INSECURE (security.insecure in {sc})" in r.stdout, r.stdout[:1500]
    assert not (out / "keys").exists()
    why = f"security.insecure in {sc}"
    assert f"INSECURE ({why})" in (out / "logs" / "firmware-A.log").read_text()
    meta = mcap_metadata(out / "run.mcap", "security")
    assert meta == {"secured": "false", "keys": "", "insecure_because": why}, meta
    line = security_line(str(out))
    assert line is not None and line.startswith(f"security: INSECURE ({why})"), line
    # --insecure on a scenario that does not say so: the log names the flag
    plain = tmp_path / "run2"
    r = _cli("sitl", str(one_car(tmp_path, "flag_run")), "--out", str(plain), "--lockstep", "--duration", "1",
             "--no-figures", "--insecure", timeout_s=300)
    assert r.returncode == 0 and "dualbeacon sitl: INSECURE (--insecure)" in r.stdout, r.stdout[-1500:]
    assert mcap_metadata(plain / "run.mcap", "security")["insecure_because"] == "--insecure"
