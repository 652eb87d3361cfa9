"""tools.cmd_sitl.ForkedProcess: a child forked from the launcher behaves like the exec'd one.

Real forks of this interpreter running real ``dualbeacon`` commands: exit codes, the log, signals,
the wait timeout, and the child's own session and environment.
"""
from __future__ import annotations

import os
import pathlib
import signal
import subprocess
import sys

import pytest

from tools.cmd_sitl import CLI, Child, ForkedProcess

ROOT = pathlib.Path(__file__).resolve().parent.parent


@pytest.fixture(autouse=True)
def _no_zenoh_in_this_process(request: pytest.FixtureRequest):
    """ForkedProcess refuses to fork once this process has opened a Zenoh session (see the last test);
    the test session opens some in other files, so these run where it has not (``make test``'s order)."""
    from comms.session import zenoh_started_here

    if zenoh_started_here() and "refused_clearly" not in request.node.name:
        pytest.skip("this test process has opened a Zenoh session (test order): a fork cannot use Zenoh")


def _fork(tmp_path: pathlib.Path, argv: list[str], env: dict[str, str] | None = None) -> tuple[ForkedProcess, pathlib.Path]:
    log_path = tmp_path / "child.log"
    with log_path.open("wb") as log:
        proc = ForkedProcess(argv, log, dict(os.environ, **(env or {})))
    return proc, log_path


def test_exit_code_and_log_of_a_failing_command(tmp_path: pathlib.Path) -> None:
    """A command that fails with a config error exits 2 and says why in its log, as the exec'd one does."""
    proc, log = _fork(tmp_path, ["firmware", "--scenario", str(tmp_path / "missing.yaml"), "--robot", "A"])
    assert proc.wait(60) == 2
    text = log.read_text()
    assert "dualbeacon firmware: error" in text and "missing.yaml" in text, text
    exec_ = subprocess.run([sys.executable, "-m", "tools.cli", "firmware", "--scenario",
                            str(tmp_path / "missing.yaml"), "--robot", "A"], cwd=ROOT, capture_output=True, text=True)
    assert exec_.returncode == proc.returncode


def test_signal_wait_timeout_and_own_session(tmp_path: pathlib.Path) -> None:
    """A long-running child (the remote, waiting for its lockstep schedule): own session, killable by
    SIGTERM (default handler, not the launcher's), and ``wait`` times out like Popen's."""
    sc = ROOT / "scenarios" / "paper" / "position_sync.yaml"
    proc, _log = _fork(tmp_path, ["remote", "--scenario", str(sc), "--duration", "60", "--lockstep",
                                  "--zenoh-listen", "tcp/127.0.0.1:0"])
    try:
        with pytest.raises(subprocess.TimeoutExpired):
            proc.wait(0.3)
        assert proc.poll() is None
        assert os.getsid(proc.pid) == proc.pid != os.getsid(0)
        proc.send_signal(signal.SIGTERM)
        code = proc.wait(30)
        assert code in (-signal.SIGTERM, 0, 130), code
    finally:
        if proc.poll() is None:
            proc.kill()
            proc.wait(10)


def test_child_start_with_fork_runs_the_command_into_its_log(tmp_path: pathlib.Path) -> None:
    """``Child.start(env, fork=True)`` forks the command after ``CLI`` and logs what it says."""
    c = Child("report", [*CLI, "report", str(tmp_path / "nothing-here")], tmp_path / "r.log")
    c.start(dict(os.environ), fork=True)
    code = c.proc.wait(60)
    c.log.close()
    assert code != 0 and "nothing-here" in c.log_path.read_text()


def test_fork_refuses_a_command_that_is_not_dualbeacon(tmp_path: pathlib.Path) -> None:
    c = Child("ls", ["ls", "-l"], tmp_path / "ls.log")
    with pytest.raises(ValueError, match="dualbeacon command"):
        c.start(dict(os.environ), fork=True)
    c.log.close()


def test_fork_after_a_zenoh_session_is_refused_clearly() -> None:
    """Zenoh's runtime threads do not survive fork(): a child forked after the parent opened a session
    hangs in its own Zenoh calls. ForkedProcess refuses, and says why. In a fresh interpreter."""
    code = ("import io\n"
            "from comms.session import ZenohConfig, open_session, zenoh_started_here\n"
            "from tools.cmd_sitl import ForkedProcess\n"
            "from base.errors import EnvironmentUnavailable\n"
            "print(zenoh_started_here())\n"
            "open_session(ZenohConfig(listen=['tcp/127.0.0.1:0'])).close()\n"
            "print(zenoh_started_here())\n"
            "try:\n"
            "    ForkedProcess(['remote'], io.BytesIO(), {})\n"
            "except EnvironmentUnavailable as exc:\n"
            "    print('refused:', exc)\n")
    out = subprocess.run([sys.executable, "-c", code], cwd=ROOT, capture_output=True, text=True, timeout=60)
    lines = out.stdout.splitlines()
    assert lines[:2] == ["False", "True"], (out.stdout, out.stderr[-500:])
    assert lines[2].startswith("refused: cannot fork `dualbeacon remote`") and "--spawn exec" in lines[2], lines
