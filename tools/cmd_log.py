"""``dualbeacon log``: recover, inspect and export MCAP logs.

- ``dualbeacon log recover BROKEN.mcap -o FIXED.mcap``: rebuild a file cut off
  by SIGKILL (no summary, no footer, a torn last chunk) from every complete
  record: all complete chunks, with their schemas and channels, plus metadata
  and attachments. The output has a full summary and index.
- ``dualbeacon log info LOG.mcap``: channels, schemas, message counts, rates,
  duration and metadata (including the recorder's ``loss_summary``).
- ``dualbeacon log export LOG.mcap --can out.log|out.asc|out.blf``: write the
  raw CAN frames (``dualbeacon.CanFrame`` channels) with python-can's writers
  (candump ``.log``, Vector ``.asc``, Vector ``.blf``, ``.csv``) through
  :class:`hal.bus.FrameLogWriter`.
"""
from __future__ import annotations

import argparse
import json
import os
import sys
from dataclasses import dataclass, field
from typing import Any, Iterator

from mcap.exceptions import McapError
from mcap.reader import make_reader
from mcap.records import Attachment, Channel, Chunk, Footer, Header, Message, Metadata, Schema
from mcap.stream_reader import StreamReader, breakup_chunk
from mcap.writer import CompressionType, Writer

from hal.frames import Frame
from base.errors import LogError

CAN_FRAME_SCHEMA = "dualbeacon.CanFrame"


# --------------------------------------------------------------------------- helpers
def _open(path: str, mode: str = "rb"):
    try:
        return open(path, mode)
    except FileNotFoundError as exc:
        raise LogError(f"{path}: no such file") from exc
    except IsADirectoryError as exc:
        raise LogError(f"{path}: is a directory, not an MCAP file") from exc
    except OSError as exc:
        raise LogError(f"{path}: cannot open: {exc.strerror or exc}") from exc


def _check_magic(path: str, f) -> None:
    head = f.read(8)
    f.seek(0)
    if head != b"\x89MCAP0\r\n":
        raise LogError(f"{path}: not an MCAP file (bad magic)")


def open_reader(path: str):
    """Open ``path`` with the mcap library's indexed reader, or raise :class:`LogError`.

    Returns
    -------
    (file, reader, summary)
        The caller closes ``file``.

    Raises
    ------
    LogError
        Missing, not MCAP, or without a summary (not closed: run ``log recover``).
    """
    f = _open(path)
    try:
        _check_magic(path, f)
        reader = make_reader(f)
        summary = reader.get_summary()
    except LogError:
        f.close()
        raise
    except Exception as exc:
        f.close()
        raise LogError(f"{path}: unreadable MCAP ({type(exc).__name__}: {exc}); "
                       f"if it was cut off, try: dualbeacon log recover {path} -o FIXED.mcap") from exc
    if summary is None:
        f.close()
        raise LogError(f"{path}: no summary: the file was not closed cleanly; "
                       f"run: dualbeacon log recover {path} -o FIXED.mcap")
    return f, reader, summary


# --------------------------------------------------------------------------- recover
@dataclass
class RecoverResult:
    """What :func:`recover` found and wrote."""

    chunks: int = 0
    messages: int = 0
    schemas: int = 0
    channels: int = 0
    metadata: int = 0
    attachments: int = 0
    complete: bool = False          #: the input had its footer (it was not cut off)
    bytes_in: int = 0               #: input size, bytes
    bytes_used: int = 0             #: bytes up to the end of the last complete record
    stop_reason: str = ""           #: why reading stopped before the footer, if it did
    orphan_messages: int = 0        #: messages whose channel record was lost (not written)
    per_topic: dict[str, int] = field(default_factory=dict)


def _records_until_broken(path: str, result: RecoverResult) -> Iterator[Any]:
    """Yield every complete top-level record (chunks not broken up) until the file ends or breaks."""
    f = _open(path)
    with f:
        _check_magic(path, f)
        result.bytes_in = os.fstat(f.fileno()).st_size
        stream = StreamReader(f, emit_chunks=True, record_size_limit=1 << 31)
        it = iter(stream.records)
        while True:
            try:
                record = next(it)
            except StopIteration:
                return
            except Exception as exc:  # EndOfFile, struct.error, a torn record...
                result.stop_reason = f"{type(exc).__name__} {exc}".strip() or "truncated"
                return
            result.bytes_used = f.tell()  # after the record: the reader reads exactly what each record holds
            if isinstance(record, Chunk):
                try:
                    inner = breakup_chunk(record, validate_crc=True)
                except Exception as exc:
                    result.stop_reason = f"bad chunk at byte {result.bytes_used}: {type(exc).__name__} {exc}"
                    return
                yield record, inner
            else:
                yield record, None
            if isinstance(record, Footer):
                result.complete = True
                return


def recover(src: str, dst: str, *, chunk_size: int = 512 * 1024) -> RecoverResult:
    """Rebuild ``dst`` from every complete record of ``src``.

    Parameters
    ----------
    src : str
        A possibly truncated MCAP file (e.g. its writer was SIGKILLed).
    dst : str
        The file to write, with summary and index. Must differ from ``src``.
    chunk_size : int, optional
        Chunk size of the output, bytes.

    Returns
    -------
    RecoverResult
        Counts of what was recovered and where reading stopped.

    Raises
    ------
    LogError
        If ``src`` is missing or not MCAP, or ``dst`` cannot be written.
    """
    if os.path.abspath(src) == os.path.abspath(dst):
        raise LogError(f"{src}: recover writes a new file; give a different -o")
    res = RecoverResult()
    try:
        out = open(dst, "wb")
    except OSError as exc:
        raise LogError(f"{dst}: cannot create: {exc.strerror or exc}") from exc
    with out:
        writer: Writer | None = None
        schema_map: dict[int, int] = {0: 0}
        channel_map: dict[int, int] = {}
        topics: dict[int, str] = {}
        pending_schemas: dict[int, Schema] = {}

        def start(header: Header | None) -> Writer:
            w = Writer(out, chunk_size=chunk_size, compression=CompressionType.ZSTD)
            w.start(profile=header.profile if header else "", library=(header.library if header else "") + " (recovered by dualbeacon log recover)")
            return w

        def on_schema(s: Schema) -> None:
            if s.id not in schema_map:
                schema_map[s.id] = writer.register_schema(s.name, s.encoding, s.data)
                res.schemas += 1

        def on_channel(c: Channel) -> None:
            if c.id not in channel_map:
                sid = schema_map.get(c.schema_id)
                if sid is None and c.schema_id in pending_schemas:
                    on_schema(pending_schemas[c.schema_id])
                    sid = schema_map[c.schema_id]
                channel_map[c.id] = writer.register_channel(c.topic, c.message_encoding, sid or 0, dict(c.metadata))
                topics[c.id] = c.topic
                res.channels += 1

        def on_message(m: Message) -> None:
            cid = channel_map.get(m.channel_id)
            if cid is None:
                res.orphan_messages += 1
                return
            writer.add_message(cid, m.log_time, m.data, m.publish_time, m.sequence)
            res.messages += 1
            t = topics[m.channel_id]
            res.per_topic[t] = res.per_topic.get(t, 0) + 1

        for record, inner in _records_until_broken(src, res):
            if writer is None:
                writer = start(record if isinstance(record, Header) else None)
                if isinstance(record, Header):
                    continue
            if inner is not None:  # a complete chunk
                res.chunks += 1
                for r in inner:
                    if isinstance(r, Schema):
                        on_schema(r)
                    elif isinstance(r, Channel):
                        on_channel(r)
                    elif isinstance(r, Message):
                        on_message(r)
            elif isinstance(record, Schema):
                on_schema(record)
            elif isinstance(record, Channel):
                on_channel(record)
            elif isinstance(record, Message):
                on_message(record)
            elif isinstance(record, Metadata):
                writer.add_metadata(record.name, dict(record.metadata))
                res.metadata += 1
            elif isinstance(record, Attachment):
                writer.add_attachment(record.create_time, record.log_time, record.name, record.media_type,
                                      record.data)
                res.attachments += 1
            # Header, DataEnd, indexes, statistics, summary offsets, footer: rebuilt by the writer
        if writer is None:
            writer = start(None)
        writer.finish()
    return res


# --------------------------------------------------------------------------- info
def _fmt_time(ns: int) -> str:
    import datetime as _dt

    if ns > 10**17:  # a real epoch time
        return _dt.datetime.fromtimestamp(ns / 1e9, _dt.timezone.utc).strftime("%Y-%m-%d %H:%M:%S.%f")[:-3] + " UTC"
    return f"{ns / 1e9:.3f} s"


def _table(rows: list[tuple[str, ...]], right: set[int] = frozenset()) -> str:
    widths = [max(len(r[i]) for r in rows) for i in range(len(rows[0]))]
    lines = []
    for k, r in enumerate(rows):
        lines.append("  ".join(c.rjust(w) if i in right else c.ljust(w) for i, (c, w) in enumerate(zip(r, widths))).rstrip())
        if k == 0:
            lines.append("  ".join("-" * w for w in widths))
    return "\n".join(lines)


def info(path: str) -> dict[str, Any]:
    """Summarise a log.

    Returns
    -------
    dict
        ``channels`` (list of dicts: topic, schema, schema_encoding,
        message_encoding, messages, rate_hz), ``messages``, ``chunks``,
        ``start_ns``, ``end_ns``, ``duration_s``, ``metadata`` (name -> dict),
        ``attachments`` (names), ``library``, ``profile``.
    """
    f, reader, summary = open_reader(path)
    with f:
        st = summary.statistics
        header = reader.get_header()
        dur = (st.message_end_time - st.message_start_time) / 1e9 if st and st.message_count else 0.0
        channels = []
        for cid, ch in sorted(summary.channels.items()):
            sc = summary.schemas.get(ch.schema_id)
            n = st.channel_message_counts.get(cid, 0) if st else 0
            channels.append({"id": cid, "topic": ch.topic, "schema": sc.name if sc else "",
                             "schema_encoding": sc.encoding if sc else "", "message_encoding": ch.message_encoding,
                             "messages": n, "rate_hz": n / dur if dur > 0 else 0.0})
        meta = {m.name: dict(m.metadata) for m in reader.iter_metadata()}
        atts = [a.name for a in summary.attachment_indexes]
        compression = sorted({c.compression or "none" for c in summary.chunk_indexes})
    return {"path": path, "library": header.library, "profile": header.profile, "channels": channels,
            "messages": st.message_count if st else 0, "chunks": st.chunk_count if st else 0,
            "start_ns": st.message_start_time if st else 0, "end_ns": st.message_end_time if st else 0,
            "duration_s": dur, "metadata": meta, "attachments": atts, "compression": compression}


def print_info(d: dict[str, Any], out=None) -> None:
    """Print :func:`info` as tables (to ``out``, default stdout)."""
    out = out or sys.stdout
    p = lambda *a: print(*a, file=out)  # noqa: E731
    p(f"file:      {d['path']} ({os.path.getsize(d['path']) / 1e6:.2f} MB)")
    p(f"library:   {d['library']}   profile: {d['profile'] or '-'}")
    p(f"messages:  {d['messages']} in {d['chunks']} chunks ({', '.join(d['compression']) or '-'})")
    if d["messages"]:
        p(f"start:     {_fmt_time(d['start_ns'])}")
        p(f"end:       {_fmt_time(d['end_ns'])}")
        p(f"duration:  {d['duration_s']:.3f} s")
    p("")
    rows = [("topic", "messages", "rate Hz", "schema", "encoding")]
    for c in d["channels"]:
        rows.append((c["topic"], str(c["messages"]), f"{c['rate_hz']:.1f}", c["schema"],
                     f"{c['message_encoding']}/{c['schema_encoding'] or '-'}"))
    p(_table(rows, right={1, 2}))
    if d["metadata"]:
        p("")
        p("metadata:")
        for name, kv in d["metadata"].items():
            p(f"  {name}:")
            for k, v in kv.items():
                p(f"    {k}: {v}")
    if d["attachments"]:
        p("")
        p("attachments: " + ", ".join(d["attachments"]))


# --------------------------------------------------------------------------- export
def iter_can_frames(path: str) -> Iterator[tuple[str, int, dict[str, Any]]]:
    """Yield ``(topic, log_time_ns, frame_dict)`` for every raw CAN frame, in log-time order.

    Raw frames are the messages of channels with schema ``dualbeacon.CanFrame``.

    Raises
    ------
    LogError
        See :func:`open_reader`.
    """
    f, reader, summary = open_reader(path)
    with f:
        topics = [ch.topic for ch in summary.channels.values()
                  if summary.schemas.get(ch.schema_id) is not None
                  and summary.schemas[ch.schema_id].name == CAN_FRAME_SCHEMA]
        if not topics:
            return
        for _sc, ch, msg in reader.iter_messages(topics=topics, log_time_order=True):
            yield ch.topic, msg.log_time, json.loads(msg.data)


def frame_bytes(d: dict[str, Any]) -> bytes:
    """The payload of a logged ``dualbeacon.CanFrame`` (from ``data``, else ``data_hex``)."""
    if d.get("data") is not None:
        return bytes(d["data"])
    return bytes.fromhex(d.get("data_hex", ""))


def logged_frame(d: dict[str, Any], log_time_ns: int) -> Frame:
    """A :class:`hal.frames.Frame` from a logged ``dualbeacon.CanFrame`` message.

    ``timestamp_s`` is the frame's receive time (the log time when absent), s.
    """
    data = frame_bytes(d)
    ts = d.get("timestamp_s")
    return Frame(arbitration_id=int(d["arbitration_id"]), data=data,
                 timestamp_s=float(ts) if ts is not None else log_time_ns / 1e9,
                 is_extended_id=bool(d.get("is_extended_id")), is_error_frame=bool(d.get("is_error_frame")),
                 is_remote_frame=bool(d.get("is_remote_frame")), dlc=int(d.get("dlc", len(data))),
                 channel=d.get("channel"))


def export_can(path: str, out_path: str) -> int:
    """Write every raw CAN frame of ``path`` to ``out_path`` (.log candump, .asc, .blf).

    Uses python-can's writers through :class:`hal.bus.FrameLogWriter`.

    Returns
    -------
    int
        Frames written.

    Raises
    ------
    LogError
        Bad log, unsupported suffix, or the output cannot be created.
    """
    from hal.bus import FrameLogWriter
    from base.errors import BusError

    frames = iter_can_frames(path)
    first = next(frames, None)  # open the log (and fail) before creating the output
    try:
        writer = FrameLogWriter(out_path)
    except BusError as exc:
        raise LogError(str(exc).replace("unsupported CAN log format", "unsupported CAN export format")) from exc
    with writer:
        if first is not None:
            writer.write(logged_frame(first[2], first[1]))
            for _topic, t, d in frames:
                writer.write(logged_frame(d, t))
    return writer.frames


# --------------------------------------------------------------------------- CLI
def add_arguments(parser: argparse.ArgumentParser) -> None:
    sub = parser.add_subparsers(dest="log_command", metavar="ACTION")
    sub.required = True
    r = sub.add_parser("recover", help="rebuild a log cut off by SIGKILL from its complete chunks")
    r.add_argument("src", metavar="BROKEN.mcap")
    r.add_argument("-o", "--out", required=True, metavar="FIXED.mcap")
    i = sub.add_parser("info", help="channels, counts, duration, schemas, metadata")
    i.add_argument("src", metavar="LOG.mcap")
    i.add_argument("--json", action="store_true", help="print as JSON")
    e = sub.add_parser("export", help="export raw CAN frames with python-can's writers")
    e.add_argument("src", metavar="LOG.mcap")
    e.add_argument("--can", required=True, metavar="OUT.{log,asc,blf,csv}")


def main(args: argparse.Namespace) -> int:
    if args.log_command == "recover":
        res = recover(args.src, args.out)
        state = "complete file (had its footer)" if res.complete else f"cut off ({res.stop_reason})"
        print(f"{args.src}: {state}; used {res.bytes_used} of {res.bytes_in} bytes")
        print(f"{args.out}: {res.messages} messages in {res.chunks} complete chunks, {res.channels} channels, "
              f"{res.schemas} schemas, {res.metadata} metadata, {res.attachments} attachments"
              + (f"; {res.orphan_messages} messages without channel dropped" if res.orphan_messages else ""))
        return 0
    if args.log_command == "info":
        d = info(args.src)
        if args.json:
            print(json.dumps(d, indent=2))
        else:
            print_info(d)
        return 0
    if args.log_command == "export":
        n = export_can(args.src, args.can)
        print(f"{args.can}: {n} CAN frames")
        return 0
    raise LogError(f"unknown log action {args.log_command}")  # pragma: no cover
