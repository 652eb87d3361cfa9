"""Fleet commands over REAL Zenoh sessions with the fleet's keys, TLS and ACL: the remote's signed commands
reach the car they name (or all), forged or unsigned ones are rejected and counted, the car answers."""
from __future__ import annotations

import pathlib
import time
from collections.abc import Callable

import pytest

from comms import auth, keystore, messages as m, tls
from comms.command_pub import CommandPublisher
from comms.link import BeaconLink
from comms.session import ZenohConfig, free_port, loopback_mesh, open_session
from tools import keys
from tests.sitl_helpers import until

pytestmark = pytest.mark.timeout(60)

FLEET = "cfleet"
CARS = ["A", "B"]
HEARS = {"A": ["B"], "B": ["A"]}
REF_TO = ["A"]   # B hears no reference, and still hears its commands



@pytest.fixture(scope="module")
def keydir(tmp_path_factory: pytest.TempPathFactory) -> pathlib.Path:
    root = tmp_path_factory.mktemp("keys") / "fleet"
    keys.init(root, FLEET, CARS, ["127.0.0.1"])
    return root


def guard(root: pathlib.Path, member: str, trusts: list[str]) -> auth.Guard:
    return auth.Guard(keystore.signer(root, member, auth.wall_us), keystore.verifier(root, trusts))


def secured(root: pathlib.Path, member: str, cfg: ZenohConfig, acl: bool = True) -> ZenohConfig:
    rules = tls.acl(FLEET, tls.rights(FLEET, HEARS, REF_TO)) if acl else {"enabled": False}
    return tls.secure(cfg, keystore.credentials(root, member), rules)


def test_the_acl_lets_every_car_hear_its_commands_and_the_remote_its_acks() -> None:
    r = tls.rights(FLEET, HEARS, REF_TO)
    assert m.command_key(FLEET, "B") in r["car-B"].subscribe and m.command_key(FLEET, "all") in r["car-B"].subscribe
    assert m.command_key(FLEET, "A") not in r["car-B"].subscribe
    assert m.ack_key(FLEET, "B") in r["car-B"].put and m.ack_key(FLEET, "A") not in r["car-B"].put
    assert m.ack_wildcard(FLEET) in r["remote"].subscribe
    assert auth.expected_signer(m.command_key(FLEET, "all")) == "remote"
    assert auth.expected_signer(m.ack_key(FLEET, "B")) == "car-B"


def test_signed_commands_reach_their_car_and_forgeries_are_counted(keydir: pathlib.Path) -> None:
    # the ACL off on A, as for an insider behind a router: only the signatures stand in its way
    cfgs = loopback_mesh(3, lease_ms=1000)
    a = BeaconLink(secured(keydir, "car-A", cfgs[0], acl=False), FLEET, "A", ["B"], True, beacon_period_s=0.5,
                   guard=guard(keydir, "car-A", ["car-B", "remote"]))
    b = BeaconLink(secured(keydir, "car-B", cfgs[1]), FLEET, "B", ["A"], False, beacon_period_s=0.5,
                   guard=guard(keydir, "car-B", ["car-A", "remote"]))
    rs = open_session(secured(keydir, "remote", cfgs[2]))
    remote = CommandPublisher(rs, FLEET, guard(keydir, "remote", ["car-A", "car-B"]))
    spy_ep = f"tcp/127.0.0.1:{free_port()}"
    spy = open_session(secured(keydir, "recorder", ZenohConfig(listen=[spy_ep], connect=[*cfgs[0].listen,
                                                                                         *cfgs[1].listen]), acl=False))
    try:
        # the remote's heartbeat is heard by both (the dead-man's input), B without the reference
        assert until(lambda: (remote.send(m.CommandKind.HEARTBEAT), a.remote_heard_s() is not None
                              and b.remote_heard_s() is not None)[1])
        sent = remote.send("kill", "B")
        assert until(lambda: b.commands_accepted == 1)
        got = b.take_commands()
        assert [(c.command, c.target, c.seq) for c in got] == [(m.CommandKind.KILL, "B", sent.seq)]
        assert a.commands_accepted == 0 and not a.take_commands()   # not A's
        remote.send("stop", "all")
        assert until(lambda: a.commands_accepted == 1 and b.commands_accepted == 2)
        assert [c.command for c in a.take_commands()] == [m.CommandKind.STOP]
        # forged: unsigned, and signed by a member that is not the remote
        forged = m.encode_command(m.Command(time.time(), 10_000, m.CommandKind.ARM, "A"))
        spy.put(m.command_key(FLEET, "A"), forged)
        insider = auth.Signer("recorder", bytes(32), auth.wall_us)
        spy.put(m.command_key(FLEET, "A"), insider.sign(m.command_key(FLEET, "A"), forged))
        assert until(lambda: a.counters()["command_rejected"]["unsigned"] >= 1
                     and a.counters()["command_rejected"]["unknown_sender"] >= 1)
        assert a.commands_accepted == 1 and not a.take_commands()
        # the car answers; the remote verifies the ack with the car's key
        b.publish_ack(m.CommandAck(1.0, 0, sent.seq, "B", m.CommandKind.ARM, False, "not_upright"))
        assert until(lambda: len(remote.acks) == 1), remote.ack_rejected
        assert remote.acks[0].reason == "not_upright" and not remote.acks[0].accepted
    finally:
        remote.close()
        for s in (spy, rs):
            s.close()
        b.close()
        a.close()


def test_lockstep_commands_are_kept_once_by_their_sender_time(keydir: pathlib.Path) -> None:
    cfgs = loopback_mesh(2, lease_ms=1000)
    a = BeaconLink(cfgs[0], FLEET, "A", [], False, beacon_period_s=0.5)
    rs = open_session(cfgs[1])
    remote = CommandPublisher(rs, FLEET)
    try:
        assert until(lambda: (remote.send(m.CommandKind.HEARTBEAT), a.remote_heard_s() is not None)[1])
        for _ in range(3):   # a lockstep remote sends its schedule again whenever a car appears
            remote.send("stop", "A", timestamp_s=2.0, seq=0)
            remote.send("arm", "all", timestamp_s=4.0, seq=1)
        assert until(lambda: a.commands_accepted == 2)
        time.sleep(0.2)
        assert a.commands_accepted == 2
        assert [c.command for c in a.commands_stamped(1.9975, 2.0025)] == [m.CommandKind.STOP]
        assert [c.command for c in a.commands_stamped(0.0, 10.0)] == [m.CommandKind.STOP, m.CommandKind.ARM]
    finally:
        remote.close()
        rs.close()
        a.close()
