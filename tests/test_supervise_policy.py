"""tools/supervise.py's restart policy on real child processes (short Python one-liners, no plant or bus).

Without a plant clock the supervisor injects no faults; it still watches deaths and applies the policy.
"""
from __future__ import annotations

import os
import sys
import time

from tools.cmd_sitl import Child
from tools.supervise import RestartPolicy, Supervisor


def crashing(tmp_path, name: str = "firmware-X", code: int = 1) -> Child:
    return Child(name, [sys.executable, "-c", f"import sys; sys.exit({code})"], tmp_path / f"{name}.log")


def run_until(sup: Supervisor, done, timeout_s: float = 20.0) -> None:
    end = time.monotonic() + timeout_s
    while not done() and time.monotonic() < end:
        sup.poll()
        time.sleep(0.01)
    assert done(), [(e.kind, e.text) for e in sup.events]


def renew_log(c: Child, n: int) -> None:
    c.log_path = c.log_path.with_name(f"{c.name}.restart{n}.log")


def test_on_failure_restarts_with_a_doubling_backoff_up_to_the_start_limit(tmp_path) -> None:
    sup = Supervisor([crashing(tmp_path)], RestartPolicy("on-failure", 0.05, 3, 30.0), renew=renew_log)
    sup.start(dict(os.environ))
    run_until(sup, lambda: any(e.kind == "down" for e in sup.events))
    kinds = [e.kind for e in sup.events if e.kind in ("death", "restart", "down")]
    assert kinds == ["death", "restart"] * 3 + ["death", "down"], kinds
    assert "start limit hit: 3 restarts within 30 s" in sup.events[-1].text
    deaths = [e.wall_s for e in sup.events if e.kind == "death"]
    restarts = [e.wall_s for e in sup.events if e.kind == "restart"]
    waits = [r - d for d, r in zip(deaths, restarts)]
    assert waits[0] >= 0.05 and waits[1] >= 0.1 and waits[2] >= 0.2, waits      # 0.05 s, doubled each time
    assert sup.unasked_failures() == ["firmware-X"]
    assert (tmp_path / "firmware-X.restart3.log").is_file()
    sup.stop_all(["firmware-X"], 1.0)


def test_restart_no_leaves_it_down_and_a_clean_exit_is_no_failure(tmp_path) -> None:
    sup = Supervisor([crashing(tmp_path, "firmware-X"), crashing(tmp_path, "remote", code=0)],
                     RestartPolicy("no"), renew=renew_log)
    sup.start(dict(os.environ))
    run_until(sup, lambda: sum(e.kind in ("down", "exit") for e in sup.events) == 2)
    assert [e.text for e in sup.events if e.kind == "down"] == ["firmware-X stays down: --restart no"]
    assert sup.unasked_failures() == ["firmware-X"]


def test_a_child_the_policy_never_restarts_says_why(tmp_path) -> None:
    sup = Supervisor([crashing(tmp_path, "remote")], RestartPolicy(), no_restart={"remote": "it would replay"})
    sup.start(dict(os.environ))
    run_until(sup, lambda: any(e.kind == "down" for e in sup.events))
    assert sup.events[-1].text == "remote stays down: it would replay"


def test_the_policy_options_are_checked() -> None:
    import argparse

    import pytest

    from base.errors import ConfigError
    from tools.cmd_sitl import restart_policy

    def ns(**kw):
        return argparse.Namespace(**{"restart": "on-failure", "restart_backoff": 0.5, "start_limit": "3/30", **kw})

    assert restart_policy(ns(start_limit="5/60", restart="no")) == RestartPolicy("no", 0.5, 5, 60.0)
    for bad in ("3", "x/30", "3/0", "-1/30"):
        with pytest.raises(ConfigError, match="--start-limit"):
            restart_policy(ns(start_limit=bad))
    with pytest.raises(ConfigError, match="--restart-backoff"):
        restart_policy(ns(restart_backoff=-1.0))
