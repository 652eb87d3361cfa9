"""The project's MCAP writer: JSON messages with JSON Schema, safe to kill.

Every component that writes a log (the in-process simulator, the recorder,
the benchmarks) goes through :class:`McapLog` or :class:`AsyncMcapLog`.

Encoding
--------
Messages are JSON (``message_encoding="json"``) described by a JSON Schema
(``schema_encoding="jsonschema"``), so Foxglove plots any field with no
configuration. Encoding uses :mod:`orjson` when it is installed (it is on
every producer's path) and falls back to :mod:`json` otherwise.

**NaN and infinities are written as JSON ``null``** (both encoders): JSON has
no NaN, and ``NaN`` tokens make the file unreadable for strict readers such as
Foxglove's. A reader that needs to tell "missing" from "NaN" must not rely on
the log for that distinction. numpy scalars and arrays are encoded as numbers
and lists.

Speed
-----
Messages go into the file through mcap's public ``Writer.add_message``, whose
per-message Python is most of the writing. :class:`AsyncMcapLog` moves it off
the producers' threads to its writer thread, which drains its queue in batches.

Crash safety
------------
- The file is written through an unbuffered wrapper: every record the mcap
  writer emits (header, each finished chunk, its message indexes) is handed to
  the kernel at once, so a SIGKILL loses only the chunk in progress.
  ``dualbeacon log recover`` (``tools.cmd_log``) rebuilds a file with summary
  and index from all complete chunks.
- Chunks are small (``chunk_size`` default 512 KiB uncompressed), and
  :class:`AsyncMcapLog` also closes the chunk in progress every
  ``flush_interval_s`` (default 1 s), so at most about one second is lost.
- :func:`install_signal_close` makes SIGINT and SIGTERM close the log (summary
  + index) before the process exits; logs still open at a normal interpreter
  exit (e.g. after an uncaught exception) are closed by an ``atexit`` hook.
"""
from __future__ import annotations

import atexit
import json
import math
import os
import signal
import sys
import threading
import time
import weakref
from collections import deque
from types import TracebackType
from typing import Any, Callable, Iterable, Mapping

from mcap.writer import CompressionType, Writer

from base.errors import LogError

try:  # orjson when installed: every message is encoded on its producer's thread
    import orjson as _orjson
except ImportError:  # pragma: no cover - exercised only without orjson
    _orjson = None

__all__ = [
    "McapLog",
    "AsyncMcapLog",
    "encode_json",
    "install_signal_close",
    "DEFAULT_CHUNK_SIZE",
    "LIBRARY",
]

#: Uncompressed chunk size in bytes. Small enough that a SIGKILL loses little.
DEFAULT_CHUNK_SIZE = 512 * 1024
#: Written in the MCAP header's ``library`` field.
LIBRARY = "dualbeacon-mcaplog/1"

_COMPRESSION = {"zstd": CompressionType.ZSTD, "lz4": CompressionType.LZ4, "none": CompressionType.NONE, "": CompressionType.NONE}


# --------------------------------------------------------------------------- JSON
def _sanitize(obj: Any) -> Any:
    """Return ``obj`` with NaN/inf floats replaced by None and numpy types as Python types."""
    if isinstance(obj, float):
        return obj if math.isfinite(obj) else None
    if isinstance(obj, dict):
        return {str(k): _sanitize(v) for k, v in obj.items()}
    if isinstance(obj, (list, tuple)):
        return [_sanitize(v) for v in obj]
    if hasattr(obj, "tolist"):  # numpy scalar or array
        return _sanitize(obj.tolist())
    return obj


def _default(obj: Any) -> Any:
    if hasattr(obj, "tolist"):
        return _sanitize(obj.tolist())
    if isinstance(obj, (set, frozenset)):
        return sorted(obj)
    if isinstance(obj, (bytes, bytearray, memoryview)):
        return bytes(obj).hex()
    raise TypeError(f"cannot encode {type(obj).__name__} as JSON")


if _orjson is not None:
    _OPTS = _orjson.OPT_SERIALIZE_NUMPY | _orjson.OPT_NON_STR_KEYS

    def encode_json(message: Mapping[str, Any]) -> bytes:
        """Encode one message as compact UTF-8 JSON.

        Parameters
        ----------
        message : mapping
            The message. NaN and +/-inf become ``null``; numpy values become numbers.

        Returns
        -------
        bytes
            The JSON text.
        """
        return _orjson.dumps(message, default=_default, option=_OPTS)

else:  # pragma: no cover

    def encode_json(message: Mapping[str, Any]) -> bytes:
        """Encode one message as compact UTF-8 JSON (NaN/inf -> null). See the orjson variant."""
        try:
            return json.dumps(message, separators=(",", ":"), allow_nan=False, default=_default).encode()
        except ValueError:  # a NaN somewhere
            return json.dumps(_sanitize(message), separators=(",", ":"), allow_nan=False, default=_default).encode()


def _schema_bytes(json_schema: Mapping[str, Any] | bytes | str) -> bytes:
    if isinstance(json_schema, bytes):
        return json_schema
    if isinstance(json_schema, str):
        return json_schema.encode()
    return json.dumps(json_schema, separators=(",", ":")).encode()


# --------------------------------------------------------------------------- file
class _UnbufferedFile:
    """A write-only file that hands every write straight to the kernel.

    The mcap writer wraps raw files in a ``BufferedWriter``; this object is not a
    ``RawIOBase``, so it is used as is. The writer writes whole records (a
    finished chunk is one write), so there are few system calls.
    """

    def __init__(self, path: str) -> None:
        self._fd = os.open(path, os.O_WRONLY | os.O_CREAT | os.O_TRUNC, 0o644)
        self._pos = 0

    def write(self, data: bytes | bytearray | memoryview) -> int:
        view = memoryview(data)
        n = len(view)
        while view:
            k = os.write(self._fd, view)
            view = view[k:]
        self._pos += n
        return n

    def tell(self) -> int:
        return self._pos

    def flush(self) -> None:
        pass

    def fsync(self) -> None:
        os.fsync(self._fd)

    def close(self) -> None:
        if self._fd >= 0:
            os.close(self._fd)
            self._fd = -1


# --------------------------------------------------------------------------- sync log
class McapLog:
    """Write JSON messages to an MCAP file, in the calling thread.

    Parameters
    ----------
    path : str or os.PathLike
        The file to create (truncated if it exists).
    chunk_size : int, optional
        Uncompressed chunk size in bytes (default 512 KiB). A SIGKILL loses at
        most the chunk in progress.
    compression : {'zstd', 'lz4', 'none'}, optional
        Chunk compression (default zstd).
    profile : str, optional
        The MCAP header's profile (``''`` for JSON logs).

    Examples
    --------
    >>> with McapLog("run.mcap") as log:                       # doctest: +SKIP
    ...     log.add_channel("/plant/A/state", *tools.schemas.plant_state())
    ...     log.write("/plant/A/state", t_ns, {"timestamp_s": 0.0, ...})

    Notes
    -----
    Not thread safe: use one thread, or :class:`AsyncMcapLog`. Writing to a
    topic with no channel registers it through
    :func:`tools.schemas.schema_for_topic`.
    """

    def __init__(
        self,
        path: str | os.PathLike[str],
        *,
        chunk_size: int = DEFAULT_CHUNK_SIZE,
        compression: str = "zstd",
        profile: str = "",
    ) -> None:
        self.path = os.fspath(path)
        if compression not in _COMPRESSION:
            raise LogError(f"{self.path}: unknown compression {compression!r} (zstd, lz4, none)")
        try:
            self._file = _UnbufferedFile(self.path)
        except OSError as exc:
            raise LogError(f"cannot create MCAP log {self.path}: {exc.strerror or exc}") from exc
        self._writer = Writer(self._file, chunk_size=int(chunk_size), compression=_COMPRESSION[compression])
        self._writer.start(profile=profile, library=LIBRARY)
        self._add: Callable[[int, int, bytes, int], None] = self._writer.add_message  # (channel, log, data, publish)
        self._schemas: dict[str, tuple[int, bytes]] = {}
        self._channels: dict[str, int] = {}
        self._closed = False
        self._busy = False
        self._pending_signal: int | None = None
        self._pending_logs: list[Any] | None = None
        self.message_count = 0
        self.last_chunk_time = time.monotonic()
        _OPEN_LOGS.add(self)

    # -- registration -----------------------------------------------------------------
    def add_schema(self, schema_name: str, json_schema: Mapping[str, Any] | bytes | str) -> int:
        """Register a JSON Schema once per name and return its id.

        Parameters
        ----------
        schema_name : str
            E.g. ``dualbeacon.PlantState`` or ``foxglove.SceneUpdate``.
        json_schema : dict or bytes or str
            The schema; bytes/str are stored verbatim (use that for Foxglove's
            own schema text).

        Returns
        -------
        int
            The schema id.

        Raises
        ------
        LogError
            If the name was registered before with different content.
        """
        data = _schema_bytes(json_schema)
        got = self._schemas.get(schema_name)
        if got is not None:
            if got[1] != data and json.loads(got[1]) != json.loads(data):
                raise LogError(f"{self.path}: schema {schema_name!r} registered twice with different content")
            return got[0]
        sid = self._writer.register_schema(name=schema_name, encoding="jsonschema", data=data)
        self._schemas[schema_name] = (sid, data)
        return sid

    def add_channel(
        self,
        topic: str,
        schema_name: str,
        json_schema: Mapping[str, Any] | bytes | str,
        metadata: Mapping[str, str] | None = None,
    ) -> int:
        """Register a JSON channel (idempotent per topic) and return its id.

        Parameters
        ----------
        topic : str
            E.g. ``/plant/A/state``.
        schema_name : str
            The schema's name; registered once per name.
        json_schema : dict or bytes or str
            The JSON Schema.
        metadata : mapping of str to str, optional
            Channel metadata.

        Returns
        -------
        int
            The channel id (the same id for a topic registered again).
        """
        self._check_open()
        cid = self._channels.get(topic)
        if cid is not None:
            return cid
        sid = self.add_schema(schema_name, json_schema)
        cid = self._writer.register_channel(topic=topic, message_encoding="json", schema_id=sid,
                                            metadata=dict(metadata or {}))
        self._channels[topic] = cid
        return cid

    @property
    def topics(self) -> list[str]:
        """The registered topics, in registration order."""
        return list(self._channels)

    @property
    def closed(self) -> bool:
        return self._closed

    def _auto_channel(self, topic: str) -> int:
        from tools.schemas import schema_for_topic

        name, schema = schema_for_topic(topic)
        return self.add_channel(topic, name, schema)

    # -- writing ----------------------------------------------------------------------
    def write(self, topic: str, log_time_ns: int, message: Mapping[str, Any], publish_time_ns: int | None = None) -> None:
        """Encode and write one message.

        Parameters
        ----------
        topic : str
            A registered topic (or one :func:`tools.schemas.schema_for_topic` knows).
        log_time_ns : int
            Receive/log time, ns (since the Unix epoch for real-time runs, since
            the start for simulated ones).
        message : mapping
            The message (NaN/inf are written as null).
        publish_time_ns : int, optional
            The sender's time, ns; defaults to ``log_time_ns``.
        """
        self.write_encoded(topic, log_time_ns, encode_json(message), publish_time_ns)

    def write_encoded(self, topic: str, log_time_ns: int, data: bytes, publish_time_ns: int | None = None) -> None:
        """Write one message that is already JSON-encoded (see :meth:`write`)."""
        self._busy = True
        try:
            self._check_open()
            cid = self._channels.get(topic)
            if cid is None:
                cid = self._auto_channel(topic)
            t = int(log_time_ns)
            self._add(cid, t, data, t if publish_time_ns is None else int(publish_time_ns))
            self.message_count += 1
        finally:
            self._busy = False
        if self._pending_signal is not None:
            _close_and_exit(self._pending_logs or self, self._pending_signal)

    def _write_batch(self, messages: list[tuple[int, int, bytes, int]]) -> None:
        """Write ``(channel id, log time ns, data, publish time ns)`` messages to registered channels
        (:class:`AsyncMcapLog`'s writer thread only)."""
        add = self._add
        for cid, t, data, pub in messages:
            add(cid, t, data, pub)
        self.message_count += len(messages)

    def metadata(self, name: str, data: Mapping[str, Any]) -> None:
        """Write a metadata record; values that are not strings are JSON-encoded.

        Parameters
        ----------
        name : str
            E.g. ``loss_summary``.
        data : mapping
            Key-value pairs.
        """
        self._check_open()
        self._writer.add_metadata(name, {str(k): v if isinstance(v, str) else encode_json(v).decode()
                                         for k, v in data.items()})

    def attachment(self, name: str, data: bytes, media_type: str = "application/octet-stream",
                   log_time_ns: int | None = None) -> None:
        """Attach a file (e.g. the scenario YAML).

        Parameters
        ----------
        name : str
            Attachment name, e.g. ``scenario.yaml``.
        data : bytes
            Its content.
        media_type : str, optional
            E.g. ``text/yaml``.
        log_time_ns : int, optional
            Defaults to now (Unix epoch ns).
        """
        self._check_open()
        now = time.time_ns()
        self._writer.add_attachment(create_time=now, log_time=now if log_time_ns is None else int(log_time_ns),
                                    name=name, media_type=media_type, data=bytes(data))

    def flush(self) -> None:
        """Close the chunk in progress and hand it to the kernel."""
        if not self._closed:
            self._writer.flush()
            self.last_chunk_time = time.monotonic()

    def close(self) -> None:
        """Write the last chunk, summary and index, and close the file. Safe to call twice."""
        if self._closed:
            return
        self._closed = True
        try:
            self._writer.finish()
        finally:
            self._file.close()

    def _check_open(self) -> None:
        if self._closed:
            raise LogError(f"{self.path}: the MCAP log is closed")

    def __enter__(self) -> "McapLog":
        return self

    def __exit__(self, et: type[BaseException] | None, ev: BaseException | None, tb: TracebackType | None) -> None:
        self.close()


# --------------------------------------------------------------------------- async log
_CHANNEL, _META, _ATTACH, _FLUSH = range(4)


class _Record(tuple):
    """A queued record that is not a message: ``(kind, *arguments)``. Messages are plain
    ``(channel id, log time ns, data, publish time ns)`` tuples, told apart by type."""


#: How long :class:`AsyncMcapLog`'s writer thread sleeps when its queue is empty, s. Each wake-up
#: drains everything queued, so a longer sleep means fewer wake-ups and GIL hand-overs. It only
#: delays writes: the chunk flush (``flush_interval_s``) bounds what a crash loses.
IDLE_POLL_S = 0.02


class AsyncMcapLog:
    """:class:`McapLog` with the disk work on a writer thread.

    ``write`` encodes the message and appends it to a bounded
    lock-free queue; it never blocks. When the queue is full the message is
    dropped and counted in :attr:`dropped` (reported at close and written to
    the ``mcaplog`` metadata record). Channel, metadata and attachment records
    are never dropped.

    Parameters
    ----------
    path : str or os.PathLike
        The file to create.
    chunk_size, compression, profile
        As for :class:`McapLog`.
    max_queue : int, optional
        Queue bound in messages (default 200,000: about 10 s of 3-car SITL).
    flush_interval_s : float, optional
        Close the chunk in progress when it is this old, s (default 1.0), to
        bound what a SIGKILL can lose. 0 disables.
    """

    def __init__(
        self,
        path: str | os.PathLike[str],
        *,
        chunk_size: int = DEFAULT_CHUNK_SIZE,
        compression: str = "zstd",
        profile: str = "",
        max_queue: int = 200_000,
        flush_interval_s: float = 1.0,
    ) -> None:
        self._log = McapLog(path, chunk_size=chunk_size, compression=compression, profile=profile)
        self.path = self._log.path
        self.max_queue = int(max_queue)
        self.flush_interval_s = float(flush_interval_s)
        self._q: deque[tuple] = deque()
        self._channels: dict[str, int] = {}
        self._schema_ids: dict[str, int] = {}
        self._reg_lock = threading.Lock()  # only around registration, never in write()
        self._drop_lock = threading.Lock()  # only taken when a message is dropped
        self._stop = False
        self._closed = False
        self.dropped = 0
        self.enqueued = 0  # approximate when several threads write
        self.max_depth = 0
        self.error: BaseException | None = None
        self._thread = threading.Thread(target=self._run, name=f"mcaplog:{os.path.basename(self.path)}", daemon=True)
        self._thread.start()
        _OPEN_LOGS.discard(self._log)  # closed by the writer thread, never directly at exit
        _OPEN_LOGS.add(self)

    # -- front end (any thread) --------------------------------------------------------
    def add_channel(self, topic: str, schema_name: str, json_schema: Mapping[str, Any] | bytes | str,
                    metadata: Mapping[str, str] | None = None) -> int:
        """Register a channel (idempotent per topic); see :meth:`McapLog.add_channel`.

        The id is assigned here, in the caller's thread; the record is written
        by the writer thread before any message that uses it.
        """
        with self._reg_lock:
            cid = self._channels.get(topic)
            if cid is not None:
                return cid
            data = _schema_bytes(json_schema)
            if schema_name not in self._schema_ids:
                self._schema_ids[schema_name] = len(self._schema_ids) + 1
            cid = len(self._channels) + 1
            # queue the record before publishing the id: a thread that sees the topic in
            # self._channels then always queues its messages after the channel record
            self._q.append(_Record((_CHANNEL, topic, schema_name, data, dict(metadata or {}), cid)))
            self._channels[topic] = cid
            return cid

    def write(self, topic: str, log_time_ns: int, message: Mapping[str, Any], publish_time_ns: int | None = None) -> bool:
        """Encode one message and queue it; never blocks.

        Parameters
        ----------
        topic : str
            The topic (registered, or known to :func:`tools.schemas.schema_for_topic`).
        log_time_ns : int
            Log time, ns.
        message : mapping
            The message, encoded now (so the caller may reuse the dict).
        publish_time_ns : int, optional
            The sender's time, ns (default ``log_time_ns``).

        Returns
        -------
        bool
            False if the queue was full and the message was dropped.
        """
        return self.write_encoded(topic, log_time_ns, encode_json(message), publish_time_ns)

    def write_encoded(self, topic: str, log_time_ns: int, data: bytes, publish_time_ns: int | None = None) -> bool:
        """Queue one already-encoded JSON message (see :meth:`write`)."""
        if self._closed:
            raise LogError(f"{self.path}: the MCAP log is closed")
        cid = self._channels.get(topic)
        if cid is None:
            from tools.schemas import schema_for_topic

            cid = self.add_channel(topic, *schema_for_topic(topic))
        q = self._q
        n = len(q)
        if n >= self.max_queue:
            with self._drop_lock:  # several producer threads: count every drop
                self.dropped += 1
            return False
        if n > self.max_depth:
            self.max_depth = n
        t = int(log_time_ns)
        q.append((cid, t, data, t if publish_time_ns is None else int(publish_time_ns)))
        self.enqueued += 1
        return True

    def metadata(self, name: str, data: Mapping[str, Any]) -> None:
        """Queue a metadata record (never dropped); see :meth:`McapLog.metadata`."""
        self._q.append(_Record((_META, name, dict(data))))

    def attachment(self, name: str, data: bytes, media_type: str = "application/octet-stream",
                   log_time_ns: int | None = None) -> None:
        """Queue an attachment (never dropped); see :meth:`McapLog.attachment`."""
        self._q.append(_Record((_ATTACH, name, bytes(data), media_type, log_time_ns)))

    def flush(self) -> None:
        """Ask the writer thread to close the chunk in progress."""
        self._q.append(_Record((_FLUSH,)))

    @property
    def topics(self) -> list[str]:
        return list(self._channels)

    @property
    def closed(self) -> bool:
        return self._closed

    @property
    def message_count(self) -> int:
        """Messages written to the file so far."""
        return self._log.message_count

    def close(self, timeout_s: float = 30.0) -> None:
        """Drain the queue, write summary and index, close. Safe to call twice.

        Parameters
        ----------
        timeout_s : float, optional
            How long to wait for the writer thread to drain, s.

        Raises
        ------
        LogError
            If the writer thread failed (the error is chained).
        """
        if self._closed:
            return
        self._closed = True
        self._stop = True
        if self._thread.is_alive() and self._thread is not threading.current_thread():
            self._thread.join(timeout_s)
        if self.dropped:
            print(f"mcaplog: {self.path}: dropped {self.dropped} messages (queue full at {self.max_queue})",
                  file=sys.stderr)
        if self.error is not None:
            raise LogError(f"{self.path}: MCAP writer thread failed: {self.error}") from self.error

    # -- writer thread ------------------------------------------------------------------
    def _handle(self, item: _Record) -> None:
        log = self._log
        kind = item[0]
        if kind == _CHANNEL:
            _, topic, schema_name, data, meta, cid = item
            got = log.add_channel(topic, schema_name, data, meta)
            if got != cid:  # pragma: no cover - ids are assigned in the same order
                raise LogError(f"{self.path}: channel id mismatch for {topic}: {got} != {cid}")
        elif kind == _META:
            log.metadata(item[1], item[2])
        elif kind == _ATTACH:
            log.attachment(item[1], item[2], item[3], item[4])
        elif kind == _FLUSH:
            log.flush()

    def _run(self) -> None:
        q = self._q
        log = self._log
        pop = q.popleft
        batch: list[tuple[int, int, bytes, int]] = []
        try:
            while True:
                if q:
                    # drain in a tight loop; bounded so the flush timer is still checked
                    for _ in range(min(len(q), 4096)):
                        item = pop()
                        if type(item) is tuple:
                            batch.append(item)
                        else:  # records in queue order: the messages before it first
                            log._write_batch(batch)
                            batch.clear()
                            self._handle(item)
                    log._write_batch(batch)
                    batch.clear()
                elif self._stop:
                    break
                else:
                    time.sleep(IDLE_POLL_S)  # no lock shared with write(); see IDLE_POLL_S
                if (self.flush_interval_s > 0 and log.message_count
                        and time.monotonic() - log.last_chunk_time > self.flush_interval_s):
                    log.flush()
        except BaseException as exc:  # keep the file readable whatever happened
            self.error = exc
        finally:
            try:
                if not log.closed:
                    log.metadata("mcaplog", {"messages_written": log.message_count, "messages_dropped": self.dropped,
                                             "max_queue_depth": self.max_depth, "library": LIBRARY})
            except BaseException:
                pass
            log.close()

    def __enter__(self) -> "AsyncMcapLog":
        return self

    def __exit__(self, et: type[BaseException] | None, ev: BaseException | None, tb: TracebackType | None) -> None:
        self.close()


# --------------------------------------------------------------------------- exit
_OPEN_LOGS: "weakref.WeakSet[Any]" = weakref.WeakSet()


@atexit.register
def _close_open_logs() -> None:
    """Finish every log still open at interpreter exit (summary + index), e.g. after an uncaught exception."""
    for one in list(_OPEN_LOGS):
        try:
            one.close()
        except Exception:
            pass


# --------------------------------------------------------------------------- signals
def _close_and_exit(log: Any, signum: int) -> None:
    logs = log if isinstance(log, (list, tuple)) else [log]
    for one in logs:
        if isinstance(one, McapLog):
            one._pending_signal = None
        try:
            one.close()
        except Exception as exc:  # still exit
            print(f"mcaplog: closing {getattr(one, 'path', one)} failed: {exc}", file=sys.stderr)
    if signum == signal.SIGINT:
        raise KeyboardInterrupt
    raise SystemExit(128 + signum)


def install_signal_close(
    log: "McapLog | AsyncMcapLog | Iterable[McapLog | AsyncMcapLog]",
    signals: Iterable[int] = (signal.SIGINT, signal.SIGTERM),
    on_signal: Callable[[int], None] | None = None,
) -> Callable[[], None]:
    """Make SIGINT/SIGTERM close the log(s) (summary + index) and then exit.

    After closing, SIGINT raises :class:`KeyboardInterrupt` and SIGTERM raises
    ``SystemExit(128 + signum)`` (143), so ``finally`` blocks still run. If
    the signal arrives while a :class:`McapLog` is inside ``write`` the close
    happens right after that write returns, so the file is never torn.

    Parameters
    ----------
    log : McapLog or AsyncMcapLog or iterable of them
        What to close.
    signals : iterable of int, optional
        Which signals (default SIGINT and SIGTERM).
    on_signal : callable, optional
        Called with the signal number before closing (e.g. to stop threads).

    Returns
    -------
    callable
        Restores the previous handlers.

    Notes
    -----
    Must be called from the main thread (a Python rule for signal handlers).
    """
    logs = list(log) if isinstance(log, (list, tuple, set)) else [log]
    previous: dict[int, Any] = {}

    def handler(signum: int, frame: Any) -> None:
        if on_signal is not None:
            on_signal(signum)
        busy = [one for one in logs if isinstance(one, McapLog) and one._busy]
        if busy:  # interrupted inside McapLog.write: close right after it
            for one in busy:
                one._pending_signal = signum
                one._pending_logs = logs
            return
        _close_and_exit(logs, signum)

    for s in signals:
        previous[s] = signal.signal(s, handler)

    def restore() -> None:
        for s, h in previous.items():
            signal.signal(s, h)

    return restore
