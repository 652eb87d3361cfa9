"""Run a command as an unprivileged user, on a stand-in for a host network, the way a normal user would.

``python tests/as_user.py UID [--forbid-userns] [--cwd DIR] [--env K=V ...] -- CMD ...``, run as root:

1. a private mount and network namespace for the command (nothing here touches the machine's);
2. in that network namespace a veth pair (down, its peer in the same namespace): the command sees an
   interface besides ``lo``, as on a host, so it must make its own namespace before any multicast;
3. every directory on the way to the interpreter, ``--cwd`` and each existing path given in ``--env``
   that other users may not search (``/root`` is 0700 where the interpreter is under ``/root/.pyenv``;
   pytest's ``/tmp/pytest-of-root``) is replaced, in this mount namespace only, by a 0755 tmpfs
   holding bind mounts of the entries the command needs;
4. ``--forbid-userns``: the command runs in a user namespace (UID mapped to itself, root to root) whose
   ``user.max_user_namespaces`` is 0, so it may make no user namespace of its own (what a distribution's
   sysctl does);
5. then ``setpriv`` to UID (its group the same number, no supplementary groups) with only the given
   environment (``PATH``, ``LANG``, ``TMPDIR`` and ``--env``): no ``HOME``.
"""
from __future__ import annotations

import argparse
import ctypes
import os
import pathlib
import stat
import subprocess
import sys

CLONE_NEWNS, CLONE_NEWUSER, CLONE_NEWNET = 0x00020000, 0x10000000, 0x40000000
#: Exit code when this machine cannot set the namespaces up (the tests then skip, quoting the message).
UNAVAILABLE = 77
NEEDED = [pathlib.Path(os.path.realpath(sys.executable)), pathlib.Path(sys.base_prefix).resolve(),
          pathlib.Path(sys.prefix).resolve()]


def _unshare(flags: int) -> None:
    libc = ctypes.CDLL(None, use_errno=True)
    if libc.unshare(flags) != 0:
        err = ctypes.get_errno()
        raise OSError(err, f"unshare({flags:#x}): {os.strerror(err)}")


def blocked_dirs(paths: list[pathlib.Path]) -> dict[pathlib.Path, set[str]]:
    """Directories on the way to ``paths`` that others may not search -> the entries needed in each."""
    out: dict[pathlib.Path, set[str]] = {}
    for p in paths:
        for parent, child in zip(p.parents, [p, *p.parents]):
            if parent == child:
                break
            if not parent.stat().st_mode & stat.S_IXOTH:
                out.setdefault(parent, set()).add(child.name)
    return out


def open_up(blocked: dict[pathlib.Path, set[str]]) -> None:
    """Replace each blocked directory by a 0755 tmpfs with bind mounts of its needed entries."""
    stage = pathlib.Path("/tmp") / f"as_user-stage-{os.getpid()}"
    for d in sorted(blocked, key=lambda p: len(p.parts)):
        for name in sorted(blocked[d]):
            s = stage / name
            s.mkdir(parents=True, exist_ok=True)
            subprocess.run(["mount", "--bind", str(d / name), str(s)], check=True, capture_output=True)
        subprocess.run(["mount", "-t", "tmpfs", "-o", "mode=0755", "as_user", str(d)], check=True, capture_output=True)
        for name in sorted(blocked[d]):
            (d / name).mkdir()
            subprocess.run(["mount", "--move", str(stage / name), str(d / name)], check=True, capture_output=True)
            (stage / name).rmdir()   # empty once moved (rmdir, never a recursive delete: it held a bind mount)
    if stage.exists():
        stage.rmdir()


def forbid_user_namespaces(uid: int) -> None:
    """Move this process into a user namespace (root and ``uid`` mapped to themselves) allowing no nested one."""
    r, w = os.pipe()
    pid = os.fork()
    if pid == 0:   # the helper: once the parent is in its namespace, write its maps (from outside it)
        os.close(w)
        os.read(r, 1)
        for kind in ("uid", "gid"):
            pathlib.Path(f"/proc/{os.getppid()}/{kind}_map").write_text(f"0 0 1\n{uid} {uid} 1\n")
        os._exit(0)
    os.close(r)
    _unshare(CLONE_NEWUSER)
    os.write(w, b"1")
    _, status = os.waitpid(pid, 0)
    if os.waitstatus_to_exitcode(status) != 0:
        raise OSError("could not write the user namespace's maps")
    os.setresuid(0, 0, 0)   # root of the new namespace, with its capabilities
    pathlib.Path("/proc/sys/user/max_user_namespaces").write_text("0")


def main() -> None:
    p = argparse.ArgumentParser()
    p.add_argument("uid", type=int)
    p.add_argument("--forbid-userns", action="store_true")
    p.add_argument("--cwd", default="/")
    p.add_argument("--env", action="append", default=[])
    p.add_argument("cmd", nargs="+")
    a = p.parse_args()
    cmd = a.cmd
    given = [pathlib.Path(kv.split("=", 1)[1]) for kv in a.env if "=/" in kv]
    reach = [*NEEDED, pathlib.Path(a.cwd), *given]
    try:
        _unshare(CLONE_NEWNS | CLONE_NEWNET)
        subprocess.run(["mount", "--make-rprivate", "/"], check=True, capture_output=True)
        subprocess.run(["ip", "link", "add", "asuser0", "type", "veth", "peer", "name", "asuser1"], check=True,
                       capture_output=True)
        open_up(blocked_dirs([q.resolve() for q in reach if q.exists()]))
        if a.forbid_userns:
            forbid_user_namespaces(a.uid)
    except (OSError, subprocess.CalledProcessError) as exc:
        said = exc.stderr.decode(errors="replace").strip() if isinstance(exc, subprocess.CalledProcessError) else ""
        print(f"as_user: cannot set up the user's namespaces here: {exc} {said}", file=sys.stderr)
        sys.exit(UNAVAILABLE)
    env = {"PATH": "/usr/local/bin:/usr/bin:/bin:/usr/sbin:/sbin", "LANG": "C.UTF-8",
           "TMPDIR": os.environ.get("TMPDIR", "/tmp")}
    env.update(kv.split("=", 1) for kv in a.env)
    os.chdir(a.cwd)
    os.execvpe("setpriv", ["setpriv", f"--reuid={a.uid}", f"--regid={a.uid}", "--clear-groups", "--inh-caps=-all",
                           "--", *cmd], env)


if __name__ == "__main__":
    main()
