"""A process whose BeaconLinks are never closed still exits, with its own exit code, never an abort.

``DUALBEACON_EXIT_RUNS=200 pytest tests/test_link_exit.py`` proves the exit safe (200 exits
in a row beside a CPU hog); by default each case runs 3 times.
"""
from __future__ import annotations

import os
import subprocess
import sys
import textwrap
from collections.abc import Iterator

import pytest

RUNS = int(os.environ.get("DUALBEACON_EXIT_RUNS", "3"))
pytestmark = pytest.mark.timeout(60 + 15 * RUNS)

# Beacons keep arriving on Zenoh's threads while the interpreter finalises, and neither the links nor the
# QueuedPublisher are closed.
EXIT_CHILD = textwrap.dedent(r"""
    import sys, threading, time
    sys.path.insert(0, sys.argv[1])
    from comms import threadstate
    from comms.link import BeaconLink
    from comms.messages import Beacon
    from comms.pubthread import QueuedPublisher
    from comms.session import loopback_mesh

    cfg_a, cfg_b = loopback_mesh(2)
    a = BeaconLink(cfg_a, "exitfleet", "A", [], False)
    b = BeaconLink(cfg_b, "exitfleet", "B", ["A"], False)
    q = QueuedPublisher(cfg_a.__class__(connect=cfg_b.listen))

    def flood():
        k = 0
        while True:
            a.publish_beacon(Beacon(time.time(), "A", k, 0.0, 0.0, 0.0, 0.0))
            q.put("dualbeacon/exitfleet/plant", b"x" * 64)
            k += 1
            time.sleep(0.0005)

    threading.Thread(target=flood, daemon=True).start()
    end = time.monotonic() + 10
    while b.validator.accepted < 100 and time.monotonic() < end:
        time.sleep(0.01)
    print(b.validator.accepted, len(threadstate.kept), q.published, flush=True)
    if sys.argv[2] == "raise":
        raise RuntimeError("a failure after the links were opened")
    sys.exit(0)
""")


@pytest.fixture
def cpu_hog() -> Iterator[None]:
    """A busy loop beside the test: the aborts it guards against came on a loaded machine."""
    hog = subprocess.Popen([sys.executable, "-c", "while True: pass"])
    try:
        yield
    finally:
        hog.kill()
        hog.wait(5)


@pytest.mark.parametrize("how", ["exit", "raise"])
def test_a_process_that_never_closes_its_links_still_exits(repo_root: object, how: str, cpu_hog: None) -> None:
    """BeaconLink starts no thread that keeps a process alive (its handlers, presence included, run on
    Zenoh's threads, which keep their Python thread state), and closes itself at exit, so nothing
    enters Python from a Zenoh thread while the interpreter finalises."""
    codes: dict[int, int] = {}
    for _ in range(RUNS):
        out = subprocess.run([sys.executable, "-c", EXIT_CHILD, str(repo_root), how], capture_output=True,
                             text=True, timeout=30)
        codes[out.returncode] = codes.get(out.returncode, 0) + 1
        assert out.returncode in (0, 1), (codes, out)  # 134: SIGABRT
        accepted, kept, queued = map(int, out.stdout.split())
        assert accepted >= 100 and kept >= 1 and queued >= 1, out
        if how == "raise":
            assert out.returncode == 1 and "a failure after the links were opened" in out.stderr, out
        else:
            assert out.returncode == 0, out


FORK_CHILD = textwrap.dedent(r"""
    import os, sys
    sys.path.insert(0, sys.argv[1])
    from comms.link import BeaconLink
    from comms.session import loopback_mesh

    a = BeaconLink(loopback_mesh(1)[0], "forkfleet", "A", [], False)
    pid = os.fork()
    if pid == 0:
        sys.exit(7)  # a normal exit: atexit runs in the child, which has none of Zenoh's threads
    _, status = os.waitpid(pid, 0)
    print(os.waitstatus_to_exitcode(status), flush=True)
""")


def test_a_forked_child_does_not_close_its_parents_links_at_exit(repo_root: object) -> None:
    """The parent's open links are not the child's to close: Zenoh's threads do not survive fork(), so
    their close() would hang the child's exit."""
    out = subprocess.run([sys.executable, "-c", FORK_CHILD, str(repo_root)], capture_output=True, text=True,
                         timeout=30)
    assert out.returncode == 0 and out.stdout.split() == ["7"], out
