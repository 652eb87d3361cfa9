"""Issue 22 at process level: an attacker joins a running real-time 3-car SITL (secured by default, throwaway
keys in the run directory) on every listening endpoint, and cannot take the fleet.

Once the formation has converged, for a few seconds, on every process's ``tls/`` endpoint:

- a plain ``tcp/`` peer, a TLS peer without a certificate and a peer with another CA's certificate each put
  the issue's attack: references at 1.5 m/s with seq from 10,000,000 on; none opens a session;
- car B's certificate puts the reference and car A's beacon: denied by the ACL;
- the recorder's certificate records; car B's certificate replays B's recorded beacons and the remote's
  certificate replays the recorded references (the ACL lets each put its own keys): rejected as replays.

What must hold: every car follows the remote's +0.5 m/s (not 1.5) and keeps the formation throughout
(plant truth); the replays are counted by reason in the firmwares' stop lines and telemetry, and in the
log's ``/zenoh/rejected`` with the sender each claimed.
"""
from __future__ import annotations

import pathlib
import re
import time

import numpy as np
import pytest
import zenoh

from comms import keystore, tls
from comms import messages as m
from comms.messages import Reference
from comms.session import ZenohConfig, open_session
from hal.frames import ImuSample
from tests.sitl_helpers import CanWatch, Fleet, bus_channel, mcap_messages, wait_for, write_scenario, \
    xfail_if_the_machine_stalled
from tools import keys

pytestmark = [pytest.mark.netns, pytest.mark.timeout(240)]

DURATION_S = 30.0
ATTACK_AT_S, ATTACK_S = 10.0, 5.0
FLEET = "fleet0"


def _endpoints(f: Fleet) -> list[str]:
    """Every ``tls/`` endpoint a child listens on (from the launcher's own command lines)."""
    eps = []
    for c in f.children:
        eps += [c.argv[i + 1] for i, a in enumerate(c.argv) if a == "--zenoh-listen"]
    return [tls.tls_endpoint(e) for e in eps]


def _as(root: pathlib.Path, member: str, eps: list[str]) -> zenoh.Session:
    rights = tls.rights(FLEET, {r: [x for x in "ABC" if x != r] for r in "ABC"}, list("ABC"))
    return open_session(tls.secure(ZenohConfig(connect=eps), keystore.credentials(root, member),
                                   tls.acl(FLEET, rights)))


def _stop_line(log: pathlib.Path) -> str:
    return next((ln for ln in reversed(log.read_text(errors="replace").splitlines()) if "stopped at step" in ln), "")


def test_an_attacker_on_every_endpoint_cannot_take_the_fleet(tmp_path: pathlib.Path, private_netns: None) -> None:
    sc = write_scenario(tmp_path, "first_order_undirected", "attack", duration=DURATION_S,
                        reference={"x0": -1.5, "velocity": [[0.0, 0.5]]})
    bus = bus_channel()
    f = Fleet(sc, tmp_path / "run", bus)
    other = tmp_path / "other"
    keys.init(other, FLEET, list("ABC"), ["127.0.0.1"])
    w = CanWatch(bus)
    attackers: list[zenoh.Session] = []
    counts = {"forged": 0, "replayed_beacons": 0, "replayed_references": 0}
    try:
        f.start()
        assert wait_for(lambda: w.count(ImuSample, 1) > 0, 60), f"the plant never started\n{f.logs()}"
        root = f.out / "keys"
        eps = _endpoints(f)
        assert len(eps) == 6 and all(e.startswith("tls/127.0.0.1:") for e in eps), eps
        time.sleep(ATTACK_AT_S - 4.0)
        spy = _as(root, "recorder", eps)
        attackers.append(spy)
        recorded: list[tuple[str, bytes]] = []
        spy.declare_subscriber(m.fleet_wildcard(FLEET), lambda s: recorded.append((str(s.key_expr),
                                                                                   s.payload.to_bytes())))
        time.sleep(4.0)
        f.check_running(["plant", "firmware-A", "firmware-B", "firmware-C", "recorder", "remote"])
        outsiders = [open_session(ZenohConfig(connect=[e.replace("tls/", "tcp/") for e in eps])),
                     open_session(ZenohConfig(connect=eps, extra={
                         "transport/link/tls/root_ca_certificate": str(root / "ca.pem")})),
                     _as(other, "remote", eps)]
        car_b, remote = _as(root, "car-B", eps), _as(root, "remote", eps)
        attackers += [*outsiders, car_b, remote]
        t_attack = time.time()
        replay_b = [p for k, p in recorded if k == m.beacon_key(FLEET, "B")]
        replay_r = [p for k, p in recorded if k == m.reference_key(FLEET)]
        assert replay_b and replay_r, sorted({k for k, _ in recorded})
        seq = 10_000_000
        end = time.monotonic() + ATTACK_S
        while time.monotonic() < end:
            evil = m.encode_reference(Reference(time.time(), seq, 0.0, 1.5))
            seq += 1
            for s in [*outsiders, car_b]:
                s.put(m.reference_key(FLEET), evil)
                counts["forged"] += 1
            car_b.put(m.beacon_key(FLEET, "A"), replay_b[-1])
            if replay_b:
                car_b.put(m.beacon_key(FLEET, "B"), replay_b.pop(0))
                counts["replayed_beacons"] += 1
            if replay_r:
                remote.put(m.reference_key(FLEET), replay_r.pop(0))
                counts["replayed_references"] += 1
            time.sleep(0.02)
        t_attack_end = time.time()
        assert all(list(s.info.peers_zid()) == [] for s in outsiders), "an outsider opened a session"
        time.sleep(3.0)
        f.check_running(["plant", "firmware-A", "firmware-B", "firmware-C", "recorder"])
        codes = f.stop()
        assert all(codes[f"firmware-{r}"] == 0 for r in "ABC"), (codes, f.logs())
    finally:
        for s in attackers:
            s.close()
        w.close()
        f.kill_all()

    # --- every replay counted: B's beacons by A and C, the references by all three
    lines = {r: _stop_line(f.out / "logs" / f"firmware-{r}.log") for r in "ABC"}
    for r in "ABC":
        refs = re.search(r"references (\{[^}]*\}|none rejected)", lines[r])
        assert refs and "'replay'" in refs.group(1), lines[r]
    for r in "AC":
        assert "'replay'" in lines[r].split("; references")[0], lines[r]
    print(f"attack: {counts}; stop lines: " + " | ".join(lines.values()))
    from tools.report import security_line

    line = security_line(str(f.out))  # what `dualbeacon report` prints for the run
    assert line and line.startswith("security: secured") and "'replay'" in line, line
    # every refusal the recorder saw is on /zenoh/rejected, with the sender it claimed
    rej = [msg for _tp, _t, msg in mcap_messages(f.out / "run.mcap", ["/zenoh/rejected"])]
    seen = {(x["reason"], x["sender_claimed"]) for x in rej}
    assert ("replay", "car-B") in seen and ("replay", "remote") in seen, sorted(seen)
    assert rej[-1]["rejected_total"] == len(rej), (rej[-1], len(rej))

    by: dict[str, list[tuple[float, dict]]] = {}
    topics = [f"/plant/{r}/state" for r in "ABC"] + [f"/robot/{r}/telemetry" for r in "ABC"]
    for tp, t, msg in mcap_messages(f.out / "run.mcap", topics):
        by.setdefault(tp, []).append((t * 1e-9, msg))
    rejected = [msg.get("rejected_beacons", 0) for t, msg in by["/robot/A/telemetry"] if t > t_attack_end]
    assert rejected and max(rejected) > 0, "A's telemetry counted no rejected beacon"

    with xfail_if_the_machine_stalled(f.out / "run.mcap"):
        # --- the remote keeps driving: every car at +0.5 m/s, in formation, during the attack and after
        win = [(t_attack, t_attack_end + 3.0)]
        for r in "ABC":
            v = np.array([msg["v_m_s"] for t, msg in by[f"/plant/{r}/state"] if win[0][0] <= t <= win[0][1]])
            assert len(v) > 200 * ATTACK_S, len(v)
            assert np.abs(v - 0.5).max() < 0.2, (r, v.min(), v.max())
        x = {r: {round(msg["timestamp_s"], 4): msg["x_m"] for t, msg in by[f"/plant/{r}/state"]
                 if win[0][0] <= t <= win[0][1]} for r in "ABC"}
        common = sorted(set(x["A"]) & set(x["B"]) & set(x["C"]))
        err = np.array([max(abs(x["C"][k] - x["A"][k] - 2.0), abs(x["B"][k] - x["C"][k] - 2.0)) for k in common])
        print(f"formation error during the attack: max {err.max():.4f} m")
        assert err.max() <= 0.05
