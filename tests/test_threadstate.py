"""comms.threadstate: Zenoh's threads keep their Python thread state between direct callbacks.

The first test fails when the library changes: then the workaround may no longer be needed."""
from __future__ import annotations

import json
import subprocess
import sys
import textwrap
import threading
import time

import pytest

from comms import threadstate
from comms.link import BeaconLink
from comms.messages import Beacon
from comms.session import loopback_mesh

pytestmark = pytest.mark.timeout(60)

# In a process of its own: Zenoh's runtime threads are the process's, and other tests of this
# process may already have made them keep their states.
PROBE = textwrap.dedent(r"""
    import json, sys, threading, time
    sys.path.insert(0, sys.argv[1])
    import zenoh
    from comms import threadstate
    from comms.session import loopback_mesh, open_session

    def run(keep, n=40):
        a, b = (open_session(c) for c in loopback_mesh(2))
        loc, calls = threading.local(), []
        def cb(sample):
            if keep:
                threadstate.keep_thread_state()
            calls.append((threading.get_ident(), not hasattr(loc, "seen")))
            loc.seen = True   # lives in this thread's Python thread state
        key = "dualbeacon/tsprobe/" + ("keep" if keep else "plain")
        sub = b.declare_subscriber(key, zenoh.handlers.Callback(cb, indirect=False))
        pub = a.declare_publisher(key)
        end = time.monotonic() + 5
        while not calls and time.monotonic() < end:
            pub.put(b"x"); time.sleep(0.02)
        del calls[:]
        for _ in range(n):
            pub.put(b"x"); time.sleep(0.003)
        end = time.monotonic() + 5
        while len(calls) < n and time.monotonic() < end:
            time.sleep(0.01)
        sub.undeclare(); pub.undeclare(); a.close(); b.close()
        return {"calls": len(calls), "fresh": sum(f for _, f in calls), "threads": len({t for t, _ in calls}),
                "kept": sorted(threadstate.kept & {t for t, _ in calls}) != []}

    print(json.dumps({"plain": run(False), "keep": run(True)}))
""")


def test_zenoh_direct_callbacks_get_a_new_thread_state_each_call_unless_kept(repo_root: object) -> None:
    """Why the module exists, and that it works: a ``threading.local`` set in one direct callback is
    gone in the next on the same Zenoh thread (a new thread state each call) until the thread keeps
    its state; then each thread's state is made once."""
    out = subprocess.run([sys.executable, "-c", PROBE, str(repo_root)], capture_output=True, text=True, timeout=50)
    assert out.returncode == 0, out.stderr
    r = json.loads(out.stdout)
    plain, keep = r["plain"], r["keep"]
    assert plain["calls"] == 40 and keep["calls"] == 40, r
    assert plain["fresh"] == plain["calls"], (  # every call a new state
        f"zenoh-python/PyO3 now keep a thread state between direct callbacks themselves, so "
        f"comms.threadstate may no longer be needed: {r}")
    assert not plain["kept"]
    # the warm-up call (before the 40 counted) already kept each thread it ran on, so at most the
    # threads it did not run on are fresh once
    assert keep["fresh"] <= keep["threads"] < keep["calls"], r
    assert keep["kept"], r


def test_keep_thread_state_is_idempotent_and_bounded(monkeypatch: pytest.MonkeyPatch) -> None:
    monkeypatch.setattr(threadstate, "kept", set())
    monkeypatch.setattr(threadstate, "MAX_THREADS", 2)
    results: list[tuple[bool, bool]] = []
    gate = threading.Event()

    def worker() -> None:
        results.append((threadstate.keep_thread_state(), threadstate.keep_thread_state()))
        gate.wait(5)  # alive until all three have asked, so no ident is reused

    ths = [threading.Thread(target=worker) for _ in range(3)]
    for t in ths:
        t.start()
        time.sleep(0.05)
    gate.set()
    for t in ths:
        t.join(5)
    assert results == [(True, True), (True, True), (False, False)]
    assert len(threadstate.kept) == 2


@pytest.mark.parametrize("direct", [True, False])
def test_beacon_link_keeps_the_state_of_the_zenoh_threads_that_run_its_handlers(direct: bool) -> None:
    cfg_a, cfg_b = loopback_mesh(2)
    ran_on: set[int] = set()
    kept_before = set(threadstate.kept)
    a = BeaconLink(cfg_a, "tsfleet", "A", [], False)
    b = BeaconLink(cfg_b, "tsfleet", "B", ["A"], False, direct_callbacks=direct,
                   on_beacon=lambda _b, _rx: ran_on.add(threading.get_ident()))
    try:
        end, seq = time.monotonic() + 5, 0
        while len(ran_on) == 0 or seq < 20:
            assert time.monotonic() < end, b.counters()
            a.publish_beacon(Beacon(time.time(), "A", seq, 0.0, 0.0, 0.0, 0.0))
            seq += 1
            time.sleep(0.005)
        assert b.wait_for({"A": seq - 1}, 2.0)
        assert b.validator.accepted == seq
        if direct:
            assert ran_on <= threadstate.kept  # every Zenoh thread that ran the handler keeps its state
        else:
            # zenoh-python's own Python threads, and none made to keep a state. (Not ``ran_on & kept``: a
            # kept Zenoh thread that has ended, e.g. an idle tokio blocking thread, may leave its ident to a
            # new thread.)
            assert ran_on <= {t.ident for t in threading.enumerate()}
            assert not ran_on & (threadstate.kept - kept_before)
    finally:
        a.close()
        b.close()
