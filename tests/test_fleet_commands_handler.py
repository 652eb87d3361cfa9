"""The firmware's command handler (firmware_py.commands) on a real link and a real remote (Zenoh on
loopback): each refused ARM names its check, in the ack the remote receives and in telemetry; STOP and
KILL pass through; the real-time dead-man fires once per silence."""
from __future__ import annotations

import time
from dataclasses import replace

import pytest
import yaml

from base.config import parse_scenario
from comms import messages as m
from comms.command_pub import CommandPublisher
from comms.link import BeaconLink
from comms.session import loopback_mesh, open_session
from firmware_py.commands import CommandHandler
from firmware_py.prearm import REASONS, ArmState
from tests.sitl_helpers import PAPER
from tests.sitl_helpers import until

pytestmark = pytest.mark.timeout(60)

OK = ArmState(0.0, 0.0, 0.0, True, 0.0)



@pytest.fixture
def pair():
    doc = yaml.safe_load((PAPER / "first_order_undirected.yaml").read_text())
    doc["fleet"] = "hfleet"
    doc["limits"] = {"remote_timeout_s": 0.3}
    sc = parse_scenario(doc, "h.yaml")
    cfgs = loopback_mesh(2, lease_ms=1000)
    link = BeaconLink(cfgs[0], sc.fleet, "A", ["B", "C"], True, beacon_period_s=0.5)
    rs = open_session(cfgs[1])
    remote = CommandPublisher(rs, sc.fleet)
    assert until(lambda: (remote.send(m.CommandKind.HEARTBEAT), link.remote_heard_s() is not None)[1])
    yield sc, link, remote
    remote.close()
    rs.close()
    link.close()


def arm_once(h: CommandHandler, link, remote, st: ArmState, k: int) -> tuple[bool, bool, bool]:
    n = link.commands_accepted
    remote.send("arm", "A")
    assert until(lambda: link.commands_accepted > n)
    return h.events(link, k, st, driving=False)


@pytest.mark.parametrize("state, present, reason", [
    (replace(OK, pitch_rad=0.3), {"B", "C"}, "not_upright"),
    (replace(OK, pitch_rate_rad_s=1.0), {"B", "C"}, "not_still"),
    (replace(OK, sensor_age_s=None), {"B", "C"}, "sensors_stale"),
    (OK, {"B"}, "neighbours_missing"),
    (replace(OK, fault=True), {"B", "C"}, "fault"),
])
def test_each_refused_arm_names_its_check_to_the_remote(pair, state, present, reason) -> None:
    sc, link, remote = pair
    h = CommandHandler(sc, "A", ["B", "C"], lockstep=False)
    h.heard({j: None for j in present})
    arm, stop, kill = arm_once(h, link, remote, state, 7)
    assert (arm, stop, kill) == (False, False, False)
    assert h.fields()["arm_refused_code"] == 1 + REASONS.index(reason)
    assert until(lambda: any(a.reason == reason and not a.accepted for a in remote.acks))


def test_an_arm_that_passes_stop_and_kill(pair) -> None:
    sc, link, remote = pair
    h = CommandHandler(sc, "A", ["B", "C"], lockstep=False)
    h.heard({"B": None, "C": None})
    assert arm_once(h, link, remote, OK, 1)[0] is True
    remote.send("stop", "all")
    remote.send("kill", "A")
    assert until(lambda: link.commands_accepted >= 3)
    assert h.events(link, 2, OK, driving=True)[1:] == (True, True)
    assert until(lambda: sum(a.accepted for a in remote.acks) == 3)


def test_the_dead_man_stops_a_balancing_car_once_per_silence(pair) -> None:
    sc, link, remote = pair
    h = CommandHandler(sc, "A", ["B", "C"], lockstep=False)
    assert h.events(link, 0, OK, driving=True) == (False, False, False)
    time.sleep(0.5)                                        # silent longer than 0.3 s
    assert h.events(link, 1, OK, driving=True)[1] is True
    assert h.events(link, 2, OK, driving=True)[1] is False   # once
    remote.send(m.CommandKind.HEARTBEAT)
    assert until(lambda: not h.deadman(link, True) and not h.deadman_tripped)
    time.sleep(0.5)
    assert h.events(link, 3, OK, driving=True)[1] is True and h.deadman_stops == 2
