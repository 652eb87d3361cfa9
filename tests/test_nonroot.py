"""A user who is not root (issue 26), run for real: CI runs as root, so each test drops to an unused uid.

- from the test session's private network namespace, that user can make a user + network namespace
  and route multicast to its loopback (else the tests that need one skip, saying which sysctl forbids it);
- ``dualbeacon sitl`` as that user, on a stand-in for a host network (:mod:`tests.as_user`), re-runs
  itself in a user namespace, says so and what it loses without SCHED_FIFO, loses nothing, and the
  claims a 5 s run can show hold (an xfail naming the stall where the shared machine stalled);
- where the kernel forbids user namespaces, the error names vcan0, root and the sysctls;
- the numba cache goes where that user may write, and never into another user's directory;
- the control core imports and steps from a read-only copy of the code, as a user with no home.
"""
from __future__ import annotations

import os
import pathlib
import pwd
import shutil
import subprocess
import sys
import tempfile
from collections.abc import Iterator

import pytest

from hal import netns
from tests.as_user import UNAVAILABLE
from tests.sitl_helpers import PAPER, mcap_metadata, xfail_if_the_machine_stalled

ROOT = pathlib.Path(__file__).resolve().parent.parent
AS_USER = ROOT / "tests" / "as_user.py"
PY = pathlib.Path(sys.executable)

pytestmark = [pytest.mark.skipif(os.geteuid() != 0, reason="drops from root to an unprivileged user (CI runs as root)"),
              pytest.mark.skipif(shutil.which("setpriv") is None or shutil.which("unshare") is None,
                                 reason="needs setpriv and unshare (util-linux)"),
              pytest.mark.timeout(600)]


def unused_uid(start: int = 61000) -> int:
    """A uid no account has (and, the same number, a gid no group has: setpriv uses both)."""
    import grp

    for uid in range(start, start + 1000):
        try:
            pwd.getpwuid(uid)
            continue
        except KeyError:
            pass
        try:
            grp.getgrgid(uid)
            continue
        except KeyError:
            return uid
    raise RuntimeError("no unused uid")


@pytest.fixture(scope="module")
def user() -> int:
    return unused_uid()


@pytest.fixture(scope="module")
def user_tmp(user: int) -> Iterator[pathlib.Path]:
    """A temporary directory the user owns (its TMPDIR: numba's cache, the run's output), removed after."""
    d = pathlib.Path(tempfile.mkdtemp(prefix="dualbeacon-nonroot-"))
    os.chown(d, user, user)
    d.chmod(0o755)
    yield d
    shutil.rmtree(d, ignore_errors=True)


def as_user(uid: int, tmp: pathlib.Path, *cmd: str | os.PathLike[str], forbid_userns: bool = False,
            cwd: pathlib.Path = ROOT, timeout: float = 420) -> subprocess.CompletedProcess[str]:
    """``cmd`` as ``uid`` with no home, ``TMPDIR=tmp``, on a stand-in for a host network (tests/as_user.py)."""
    argv = [sys.executable, str(AS_USER), str(uid), "--cwd", str(cwd), "--env", f"TMPDIR={tmp}",
            *(["--forbid-userns"] if forbid_userns else []), "--", *map(str, cmd)]
    r = subprocess.run(argv, capture_output=True, text=True, timeout=timeout)
    if r.returncode == UNAVAILABLE and r.stderr.startswith("as_user:"):
        pytest.skip(r.stderr.strip())
    return r


@pytest.fixture(scope="module")
def userns_allowed(user: int) -> None:
    """Skip unless the user, dropped to from this test session's namespace (private, as conftest.py made
    it, or the host's), can make a user + network namespace and route multicast to its loopback."""
    script = f"ip link set lo up && ip route add {netns.MULTICAST_ROUTE} dev lo && ip route show {netns.MULTICAST_ROUTE}"
    r = subprocess.run(["setpriv", f"--reuid={user}", f"--regid={user}", "--clear-groups", "--inh-caps=-all",
                        "unshare", "--user", "--map-root-user", "--net", "sh", "-c", script],
                       capture_output=True, text=True, timeout=30, cwd="/", env={"PATH": "/usr/bin:/bin:/usr/sbin:/sbin"})
    if r.returncode != 0:
        sysctls = netns.forbidding_sysctls()
        pytest.skip(f"this kernel makes no unprivileged user namespace: {(r.stderr or r.stdout).strip()[-300:]}"
                    + (f" (forbidden by {', '.join(sysctls)})" if sysctls else ""))
    assert r.stdout.startswith(f"{netns.MULTICAST_ROUTE} dev lo"), r.stdout


def test_a_user_namespace_from_the_test_namespace_routes_multicast_to_its_loopback(userns_allowed) -> None:
    """The fixture's check is the test: made from inside the session's private namespace, it worked."""


@pytest.mark.slow
@pytest.mark.netns
def test_sitl_as_an_unprivileged_user(user: int, user_tmp: pathlib.Path, userns_allowed) -> None:
    """A short real-time SITL of a paper scenario as a user with no home, who cannot write the checkout."""
    out = user_tmp / "run"
    r = as_user(user, user_tmp, PY, "-m", "tools.cli", "sitl", PAPER / "first_order_undirected.yaml", "--out", out,
                "--duration", "5", "--no-figures")
    print(r.stderr[-4000:])
    assert r.returncode == 0, r.stderr[-4000:]
    lines = r.stderr.splitlines()
    assert any("not root: re-running in a private user and network namespace" in ln for ln in lines)
    assert any("entered a private user and network namespace for udp_multicast" in ln for ln in lines)
    # the run was the user's: its files are theirs, its compiled kernels in its own cache under TMPDIR
    assert (out / "run.mcap").stat().st_uid == user
    assert list((user_tmp / f"dualbeacon-numba-{user}").rglob("*.nbi")), "no numba cache index written"
    # no SCHED_FIFO for this user: the launcher says what that costs and how to grant it, each process
    # names its rtprio limit
    notice = next((ln for ln in lines if "no SCHED_FIFO here" in ln), None)
    assert notice is not None and "/etc/security/limits.d" in notice and "cap_sys_nice" in notice, r.stderr[-2000:]
    assert "rtprio limit" in (out / "logs" / "plant.log").read_text()
    loss = mcap_metadata(out / "run.mcap", "loss_summary")
    assert loss is not None and loss["can_counter_gaps_total"] == "0" and loss["beacon_gaps_total"] == "0", loss

    from tools.claims import evaluate
    from tools.runlog import read_run

    run = read_run(out)
    assert run.series.t_s[-1] >= 4.9
    claims = {c.key: c for c in evaluate(run.scenario, run.series)}
    with xfail_if_the_machine_stalled(out / "run.mcap"):
        for key in ("max_pitch", "fallen_cars", "torque_saturated_share"):   # the ones 5 s can show
            assert claims[key].ok, claims[key]


def test_where_user_namespaces_are_forbidden_the_error_names_the_three_ways(user: int,
                                                                            user_tmp: pathlib.Path) -> None:
    r = as_user(user, user_tmp, PY, "-m", "tools.cli", "sitl", PAPER / "first_order_undirected.yaml", "--out",
                user_tmp / "forbidden", "--duration", "1", forbid_userns=True)
    print(r.stderr)
    assert r.returncode != 0
    err = next(ln for ln in r.stderr.splitlines() if "error:" in ln)
    assert "the virtual bus cannot connect separate processes" in err
    for way in ("vcan0", "run as root", "user.max_user_namespaces = 0", "kernel.apparmor_restrict_unprivileged_userns",
                "kernel.unprivileged_userns_clone", "dualbeacon sim"):
        assert way in err, way


CORE_STEP = """
import os
from firmware_py import core
from tools.cmd_sitl import warm_compiled_code
from base.config import load_scenario

assert core.__file__.startswith(os.getcwd()), core.__file__
warm_compiled_code(load_scenario("scenarios/paper/first_order_undirected.yaml"))   # a core step, a plant step
print("HOME", os.environ.get("HOME"), "NUMBA_CACHE_DIR", os.environ.get("NUMBA_CACHE_DIR"))
print("stepped")
"""


def test_the_control_core_steps_from_a_read_only_tree_without_home(user: int, tmp_path: pathlib.Path) -> None:
    """A copy of the code, ``chmod -R a-w``, imported and stepped by a user with no home directory."""
    tree = tmp_path / "tree"
    for part in ("base", "hal", "comms", "firmware_py", "sim_plant", "tools", "scenarios"):
        shutil.copytree(ROOT / part, tree / part, ignore=shutil.ignore_patterns("__pycache__"))
    subprocess.run(["chmod", "-R", "a-w", str(tree)], check=True)
    tmp = tmp_path / "user-tmp"
    tmp.mkdir()
    os.chown(tmp, user, user)
    tmp_path.chmod(0o755)
    try:
        r = as_user(user, tmp, PY, "-c", CORE_STEP, cwd=tree, timeout=300)
        print(r.stdout, r.stderr[-3000:])
        assert r.returncode == 0, r.stderr[-3000:]
        assert "no locator available" not in r.stderr
        assert f"HOME None NUMBA_CACHE_DIR {tmp}/dualbeacon-numba-{user}" in r.stdout
        assert "stepped" in r.stdout
        assert list((tmp / f"dualbeacon-numba-{user}").rglob("*.nbi")), "nothing cached"
        assert not list(tree.rglob("__pycache__")), "wrote into the read-only tree"
    finally:
        subprocess.run(["chmod", "-R", "u+w", str(tree)], check=False)


CACHE_CHOICE = """
import os, pathlib, sys
from base.numba_cache import cache_dir_for
print(repr(cache_dir_for(pathlib.Path("firmware_py"))))
"""


def test_numba_cache_choice_as_a_user_who_cannot_write_the_tree(user: int, tmp_path: pathlib.Path) -> None:
    """XDG_CACHE_HOME first; else a per-uid directory in TMPDIR; one another user owns is never used (its
    pickles would run as this user): then a fresh one, with the one-line warning of what it costs."""
    tmp_path.chmod(0o755)
    mine, planted = tmp_path / "mine", tmp_path / "planted"
    for d in (mine, planted):
        d.mkdir()
        os.chown(d, user, user)
    (planted / f"dualbeacon-numba-{user}").mkdir(mode=0o777)   # root's, open to everyone
    (planted / f"dualbeacon-numba-{user}").chmod(0o777)

    def choice(tmp: pathlib.Path, *env: str) -> tuple[str | None, str | None]:
        argv = [sys.executable, str(AS_USER), str(user), "--cwd", str(ROOT), "--env", f"TMPDIR={tmp}",
                *(x for kv in env for x in ("--env", kv)), "--", str(PY), "-c", CACHE_CHOICE]
        r = subprocess.run(argv, capture_output=True, text=True, timeout=120)
        if r.returncode == UNAVAILABLE and r.stderr.startswith("as_user:"):
            pytest.skip(r.stderr.strip())
        assert r.returncode == 0, r.stderr
        return eval(r.stdout.strip().splitlines()[-1])   # noqa: S307 - the repr of a tuple of str/None

    assert choice(mine, f"XDG_CACHE_HOME={mine}/xdg") == (f"{mine}/xdg/dualbeacon/numba", None)
    assert choice(mine) == (f"{mine}/dualbeacon-numba-{user}", None)
    assert choice(mine, f"NUMBA_CACHE_DIR={mine}/given") == (f"{mine}/given", None)
    fresh, warning = choice(planted)
    assert fresh is not None and fresh.startswith(f"{planted}/dualbeacon-numba-") and \
        fresh != f"{planted}/dualbeacon-numba-{user}", fresh
    assert warning is not None and "compile every kernel again at each start" in warning and "NUMBA_CACHE_DIR" in warning
