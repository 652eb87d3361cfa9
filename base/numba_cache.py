"""Where numba keeps the compiled kernels: a writable directory, chosen before numba is imported.

numba caches a ``cache=True`` function in ``__pycache__`` beside its source, else under the user's
home; where neither can be written (a read-only checkout run by a service user with no home, a car
with a read-only root filesystem, systemd's ``DynamicUser=``), decorating the function raises
``RuntimeError: cannot cache function ...: no locator available``. :func:`use_writable_cache` picks
a directory first and names it in ``NUMBA_CACHE_DIR``, which numba reads when it is imported. This
module only sets the environment: it never imports numba.
"""
from __future__ import annotations

import os
import pathlib
import stat
import sys
import tempfile

ENV = "NUMBA_CACHE_DIR"
#: Under the user's cache directory (``$XDG_CACHE_HOME``, else ``~/.cache``).
SUBDIR = ("dualbeacon", "numba")


def _writable(path: pathlib.Path) -> bool:
    """True when ``path`` is (or can be made) a directory this process can create files in."""
    try:
        path.mkdir(parents=True, exist_ok=True)
        with tempfile.TemporaryFile(dir=path):
            pass
        return True
    except OSError:
        return False


def _private(path: pathlib.Path) -> bool:
    """True when ``path`` is a directory of this user's that no other user may write (the cache holds
    pickles and machine code numba loads: another user's must never be used)."""
    try:
        path.mkdir(mode=0o700, exist_ok=True)
        st = path.lstat()
    except OSError:
        return False
    return stat.S_ISDIR(st.st_mode) and st.st_uid == os.geteuid() and not st.st_mode & (stat.S_IWGRP | stat.S_IWOTH)


def _user_cache_dir() -> pathlib.Path | None:
    xdg = os.environ.get("XDG_CACHE_HOME", "")
    if os.path.isabs(xdg):
        return pathlib.Path(xdg, *SUBDIR)
    home = os.path.expanduser("~")
    if home == "~" or not os.path.isabs(home):
        return None
    return pathlib.Path(home, ".cache", *SUBDIR)


def cache_dir_for(package_dir: pathlib.Path) -> tuple[str | None, str | None]:
    """The directory numba should cache ``package_dir``'s kernels in, and a warning line, if any.

    In order: ``$NUMBA_CACHE_DIR`` when set (kept); numba's own ``__pycache__`` beside the sources
    when writable (None: nothing to set); ``$XDG_CACHE_HOME/dualbeacon/numba`` or
    ``~/.cache/dualbeacon/numba``; ``dualbeacon-numba-<uid>`` in the temporary directory (private to
    this user); else a fresh temporary directory, with a warning that the kernels then compile anew at
    each start.

    Parameters
    ----------
    package_dir : pathlib.Path
        The directory of the package whose modules hold ``cache=True`` functions.

    Returns
    -------
    tuple
        ``(directory or None, warning or None)``.
    """
    if os.environ.get(ENV):
        return os.environ[ENV], None
    if _writable(package_dir / "__pycache__"):
        return None, None
    user = _user_cache_dir()
    if user is not None and _writable(user):
        return str(user), None
    try:
        shared = pathlib.Path(tempfile.gettempdir()) / f"dualbeacon-numba-{os.geteuid()}"
    except OSError:
        shared = None
    if shared is not None and _private(shared) and _writable(shared):
        return str(shared), None
    cost = ("numba will compile every kernel again at each start of each process (several seconds of CPU "
            f"each); set {ENV} to a writable directory to keep them")
    try:
        fresh = tempfile.mkdtemp(prefix="dualbeacon-numba-")
    except OSError:
        return None, (f"dualbeacon: warning: no writable directory for numba's cache ({package_dir} is read-only, "
                      f"no home, no temporary directory): importing the compiled kernels will fail; set {ENV}")
    return fresh, (f"dualbeacon: warning: no lasting writable directory for numba's cache ({package_dir} is read-only, "
                   f"no home, and the temporary directory's is not this user's): using {fresh}; {cost}")


def use_writable_cache(package_dir: str | os.PathLike[str]) -> None:
    """Set ``NUMBA_CACHE_DIR`` (see :func:`cache_dir_for`) unless numba's default works; warn once on stderr.

    Call it from the ``__init__`` of each package with ``cache=True`` functions, so it runs before
    numba is first imported. Idempotent.
    """
    if os.environ.get(ENV):
        return
    chosen, warning = cache_dir_for(pathlib.Path(package_dir))
    if chosen is not None:
        os.environ[ENV] = chosen
    if warning is not None:
        print(warning, file=sys.stderr, flush=True)
