"""Zenoh sessions from config, with network-safe defaults.

Every session opened here has multicast scouting **off** unless explicitly
asked for, and explicit ``listen`` / ``connect`` endpoints. An empty listen
list really means "listen nowhere" (never Zenoh's default of all
interfaces). Gossip scouting stays at Zenoh's default (on): it only spreads
the locators peers already listen on, over links they already have, and it
turns a star of peers (all connecting to one) into the full mesh that peer
mode needs (Zenoh peers do not forward for each other).

Every session also gets a deeper transmit queue for ``Priority.REAL_TIME``
(:data:`REAL_TIME_QUEUE_BATCHES`), the priority of beacons and the reference, and every
process Zenoh's receive pool as the owner of its links' sockets (:data:`ZENOH_RUNTIME_DEFAULT`).
"""
from __future__ import annotations

import atexit
import json
import os
import socket
import threading
import weakref
from dataclasses import dataclass, field
from typing import Any

import zenoh

from base.errors import CommsError

MODES = ("peer", "client", "router")

#: Batches in each link's transmit queue for ``Priority.REAL_TIME``, the beacons' and the reference's
#: (Zenoh's default 2, its maximum 16). An ``express`` message is a batch of its own, so with 2 a sender
#: whose TX thread is descheduled for two beacons drops the next (congestion control DROP, after
#: ``wait_before_drop``). Costs up to 16 x ``batch_size`` per link, allocated lazily.
REAL_TIME_QUEUE_BATCHES = 16

#: Zenoh's thread pools for every process that imports this module, unless ``ZENOH_RUNTIME`` is set
#: (Zenoh reads it once, at its first pool). A socket is served by the pool that opened it (``acc`` for
#: an accepted link, ``net`` for a dialled one), whose thread would wake an ``rx`` worker for every
#: message; handed over to ``rx``, the reader is woken directly. ``rx`` keeps two workers because one
#: can block for seconds on a dead link (eclipse-zenoh/zenoh#1101, #1876) and would stall the session.
ZENOH_RUNTIME_DEFAULT = "(rx: (worker_threads: 2), acc: (handover: rx), net: (handover: rx))"
os.environ.setdefault("ZENOH_RUNTIME", ZENOH_RUNTIME_DEFAULT)  # read by Zenoh once, at its first pool


@dataclass(frozen=True)
class ZenohConfig:
    """How to open one Zenoh session.

    Parameters
    ----------
    mode : str
        ``peer`` (default, cars talk directly), ``client`` (through a
        ``zenohd`` router) or ``router``.
    listen : list of str
        Endpoints to listen on, e.g. ``["tcp/127.0.0.1:7501"]``. Empty: none.
    connect : list of str
        Endpoints to connect to (retried in the background when absent).
    multicast_scouting : bool
        Enable UDP multicast scouting (224.0.0.224:7446). Off by default:
        it leaves loopback.
    lease_ms : int or None
        Transport lease [ms]: how long a silent link (e.g. a cut cable) takes
        to be declared dead, which also drops its liveliness tokens. None:
        Zenoh's default (10 s).
    extra : dict
        Further raw settings, ``{"path/in/config": value}``, applied last
        with ``insert_json5`` (values JSON-encoded).
    """

    mode: str = "peer"
    listen: list[str] = field(default_factory=list)
    connect: list[str] = field(default_factory=list)
    multicast_scouting: bool = False
    lease_ms: int | None = None
    extra: dict[str, Any] = field(default_factory=dict)

    @classmethod
    def from_dict(cls, d: dict[str, Any] | None, **override: Any) -> "ZenohConfig":
        """Build from a scenario's ``zenoh:`` block (keys mode, listen, connect, multicast_scouting).

        Parameters
        ----------
        d : dict or None
            The block; missing keys take the defaults.
        **override
            Values that win over the block when not None (e.g. from the command line).
        """
        d = dict(d or {})
        for k, v in override.items():
            if v is not None:
                d[k] = v
        return cls(mode=str(d.get("mode", "peer")), listen=list(d.get("listen", [])),
                   connect=list(d.get("connect", [])), multicast_scouting=bool(d.get("multicast_scouting", False)),
                   lease_ms=d.get("lease_ms"), extra=dict(d.get("extra", {})))

    def to_zenoh(self) -> zenoh.Config:
        """The ``zenoh.Config`` this describes.

        Raises
        ------
        CommsError
            Unknown mode, or a setting Zenoh refuses (named in the message).
        """
        if self.mode not in MODES:
            raise CommsError(f"zenoh mode {self.mode!r}: expected one of {MODES}")
        for ep in [*self.listen, *self.connect]:
            if not isinstance(ep, str) or "/" not in ep:
                raise CommsError(f"zenoh endpoint {ep!r}: expected '<proto>/<address>', e.g. tcp/127.0.0.1:7447")
        conf = zenoh.Config()
        settings: list[tuple[str, Any]] = [
            ("mode", self.mode),
            ("scouting/multicast/enabled", bool(self.multicast_scouting)),
            ("listen/endpoints", list(self.listen)),
            ("connect/endpoints", list(self.connect)),
            ("transport/link/tx/queue/size/real_time", REAL_TIME_QUEUE_BATCHES),
        ]
        if self.lease_ms is not None:
            settings.append(("transport/link/tx/lease", int(self.lease_ms)))
            settings.append(("transport/link/tx/keep_alive", 4))
        settings.extend(self.extra.items())
        for path, value in settings:
            try:
                conf.insert_json5(path, json.dumps(value))
            except Exception as exc:  # zenoh.ZError
                raise CommsError(f"zenoh config {path} = {value!r}: {exc}") from exc
        return conf


#: Pid of the process once it has opened a Zenoh session (see :func:`zenoh_started_here`).
_opened_in_pid: int | None = None


def zenoh_started_here() -> bool:
    """True once this process has opened a Zenoh session. Zenoh's runtime threads do not survive
    ``fork()``: a child forked after that finds a runtime without threads, and its session calls hang
    (``close()`` never returns). Importing ``zenoh`` alone is safe."""
    return _opened_in_pid == os.getpid()


def open_session(cfg: ZenohConfig) -> zenoh.Session:
    """Open a Zenoh session.

    Parameters
    ----------
    cfg : ZenohConfig
        Mode and endpoints. Multicast scouting stays off unless ``cfg`` asks.

    Returns
    -------
    zenoh.Session

    Raises
    ------
    CommsError
        Naming the endpoint when a listen endpoint cannot be bound or parsed
        (connect endpoints that are merely absent are retried, not errors); naming
        ``ZENOH_RUNTIME`` when Zenoh panics (it does on a value it cannot parse).
    """
    global _opened_in_pid
    conf = cfg.to_zenoh()
    _opened_in_pid = os.getpid()
    try:
        return zenoh.open(conf)
    except Exception as exc:  # zenoh.ZError
        msg = str(exc).split(" at /", 1)[0]
        bad = [ep for ep in [*cfg.listen, *cfg.connect] if ep.split("/", 1)[-1] in msg or ep in msg]
        where = f" (endpoint {bad[0]})" if bad else f" (listen {cfg.listen}, connect {cfg.connect})"
        raise CommsError(f"cannot open zenoh {cfg.mode} session{where}: {msg}") from exc
    except BaseException as exc:  # a Rust panic arrives as pyo3's PanicException, not an Exception
        if type(exc).__name__ != "PanicException":
            raise
        # the usual one: Zenoh builds its thread pools at the first open and panics on a ZENOH_RUNTIME
        # it cannot parse (Rust has printed its backtrace above by now)
        raise CommsError(f"cannot open zenoh {cfg.mode} session: Zenoh panicked: {str(exc)[:400]}. "
                         f"Environment ZENOH_RUNTIME={os.environ.get('ZENOH_RUNTIME')!r}: expected a RON struct "
                         f"of the pools app, acc, tx, rx, net, e.g. {ZENOH_RUNTIME_DEFAULT!r} (this project's "
                         "default, used when the variable is unset)") from None


#: Objects whose ``close()`` runs at interpreter exit if they are still alive (:func:`close_at_exit`).
_to_close: weakref.WeakSet[Any] = weakref.WeakSet()
_to_close_lock = threading.Lock()


def close_at_exit(obj: Any) -> None:
    """Have ``obj.close()`` run at interpreter exit, if ``obj`` is still alive then (held weakly).

    A Zenoh thread, or one of ours inside a Zenoh call, that takes the GIL while the interpreter
    finalises is ended by CPython with ``pthread_exit``, and that unwinding through Zenoh's Rust
    frames aborts the process (``FATAL: exception not rethrown``). ``atexit`` runs before the
    finalisation, so closing every link there leaves no thread to meet it.
    """
    with _to_close_lock:
        _to_close.add(obj)


@atexit.register
def _close_all_at_exit() -> None:
    with _to_close_lock:
        objs = list(_to_close)
        _to_close.clear()
    for obj in objs:
        try:
            obj.close()
        except Exception:  # noqa: BLE001 - exiting: close the others
            pass


def _forget_in_child() -> None:
    # a forked child has its parent's objects but none of Zenoh's threads: their close() would hang
    global _to_close, _to_close_lock
    _to_close, _to_close_lock = weakref.WeakSet(), threading.Lock()


os.register_at_fork(after_in_child=_forget_in_child)


def free_port(host: str = "127.0.0.1") -> int:
    """A TCP port that was free on ``host`` a moment ago (for tests)."""
    with socket.socket(socket.AF_INET, socket.SOCK_STREAM) as s:
        s.bind((host, 0))
        return int(s.getsockname()[1])


def loopback_mesh(n: int, base_port: int | None = None, host: str = "127.0.0.1", **kw: Any) -> list[ZenohConfig]:
    """Configs for ``n`` peers on loopback that form a full mesh.

    Peer i listens on ``tcp/<host>:<port_i>`` and connects to every peer
    j < i. The mesh is explicit, so it does not depend on gossip, and a
    restarted peer is reconnected by both sides (the connector dials again;
    the others' background retries find its listener).

    Parameters
    ----------
    n : int
        Number of peers.
    base_port : int or None
        Peer i uses ``base_port + i``; None picks free ports.
    host : str
        Address to listen on (loopback by default).
    **kw
        Further :class:`ZenohConfig` fields (e.g. ``lease_ms``).

    Returns
    -------
    list of ZenohConfig
    """
    if base_port is not None:
        ports = [base_port + i for i in range(n)]
    else:
        ports = []
        while len(ports) < n:
            p = free_port(host)
            if p not in ports:
                ports.append(p)
    eps = [f"tcp/{host}:{p}" for p in ports]
    return [ZenohConfig(mode="peer", listen=[eps[i]], connect=eps[:i], **kw) for i in range(n)]


def wait_for_token(session: zenoh.Session, key: str, timeout_s: float) -> None:
    """Block until a liveliness token on ``key`` is visible (polled, bounded).

    Raises
    ------
    CommsError
        When it has not appeared within ``timeout_s`` [s].
    """
    import time

    end = time.monotonic() + timeout_s
    while time.monotonic() < end:
        if any(r.ok is not None for r in session.liveliness().get(key, timeout=0.5)):
            return
        time.sleep(0.02)
    raise CommsError(f"{key} did not appear within {timeout_s:g} s")
