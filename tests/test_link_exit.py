"""A process whose BeaconLinks are never closed still exits, with its own exit code."""
from __future__ import annotations

import subprocess
import sys
import textwrap

import pytest

pytestmark = pytest.mark.timeout(60)

# Beacons keep arriving on Zenoh's threads while the interpreter finalises, and neither link is closed.
EXIT_CHILD = textwrap.dedent(r"""
    import sys, threading, time
    sys.path.insert(0, sys.argv[1])
    from comms.link import BeaconLink
    from comms.messages import Beacon
    from comms.session import loopback_mesh

    cfg_a, cfg_b = loopback_mesh(2)
    a = BeaconLink(cfg_a, "exitfleet", "A", [], False)
    b = BeaconLink(cfg_b, "exitfleet", "B", ["A"], False)

    def flood():
        k = 0
        while True:
            a.publish_beacon(Beacon(time.time(), "A", k, 0.0, 0.0, 0.0, 0.0))
            k += 1
            time.sleep(0.0005)

    threading.Thread(target=flood, daemon=True).start()
    end = time.monotonic() + 10
    while b.validator.accepted < 100 and time.monotonic() < end:
        time.sleep(0.01)
    print(b.validator.accepted, flush=True)
    if sys.argv[2] == "raise":
        raise RuntimeError("a failure after the links were opened")
    sys.exit(0)
""")


@pytest.mark.parametrize("how", ["exit", "raise"])
def test_a_process_that_never_closes_its_links_still_exits(repo_root: object, how: str) -> None:
    """BeaconLink starts no thread that keeps a process alive: zenoh-python's indirect callback thread
    is no daemon, so the link's handlers (presence included) run on Zenoh's own threads."""
    for _ in range(3):
        out = subprocess.run([sys.executable, "-c", EXIT_CHILD, str(repo_root), how], capture_output=True,
                             text=True, timeout=30)
        assert out.stdout.strip() and int(out.stdout.split()[0]) >= 100, out
        if how == "raise":
            assert out.returncode == 1 and "a failure after the links were opened" in out.stderr, out
        else:
            assert out.returncode == 0, out
