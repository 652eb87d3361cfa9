"""Finish a supervised SITL run's log: every recorder part and the launcher's events in one ``DIR/run.mcap``.

A recorder that was killed leaves its part cut off (no summary); the launcher restarts it into
``run.part<N>.mcap``. At the end :func:`finish_log` recovers each cut part (``dualbeacon log recover``'s
code), then writes ``run.mcap`` anew from all parts in order plus the launcher's events on ``/events``
(``foxglove.Log``, name ``launcher``) and a ``supervision`` metadata record (the events as JSON, for
``dualbeacon report``). With more than one part, or a cut one, the first part is kept as
``run.part1.mcap``; the parts stay beside the whole.
"""
from __future__ import annotations

import json
import os
import pathlib
from typing import Iterable

from mcap.reader import make_reader
from mcap.writer import CompressionType, Writer

from tools import foxglove as fx
from tools import schemas
from tools.supervise import EVENT_NAME, Event

#: the metadata record of the launcher's journal
SUPERVISION = "supervision"


def part_path(out: pathlib.Path, n: int) -> pathlib.Path:
    """The recorder's output for its ``n``-th start (1: ``run.mcap``; then ``run.part<n>.mcap``)."""
    return out / "run.mcap" if n == 1 else out / f"run.part{n}.mcap"


def is_complete(path: pathlib.Path) -> bool:
    """True when ``path`` is an MCAP with its summary (its writer finished it)."""
    try:
        with open(path, "rb") as f:
            return make_reader(f).get_summary() is not None
    except Exception:  # noqa: BLE001 - cut off, empty or missing: not complete
        return False


def finish_log(out: pathlib.Path, parts: list[pathlib.Path], events: Iterable[Event],
               t0_wall_s: float | None) -> list[str]:
    """Make ``out/run.mcap`` the whole run; return one line per thing done (for the launcher's log).

    Parameters
    ----------
    out : pathlib.Path
        The run directory.
    parts : list of pathlib.Path
        The recorder's outputs in start order (:func:`part_path`); missing ones are skipped.
    events : iterable of Event
        The launcher's journal.
    t0_wall_s : float or None
        Wall-clock time of the plant's first sensor set [s since the epoch], when seen.
    """
    from tools.cmd_log import recover

    events = list(events)
    parts = [p for p in parts if p.is_file() and p.stat().st_size > 0]
    if not parts or (len(parts) == 1 and not events and is_complete(parts[0])):
        return []
    said = []
    readable = []
    keep_parts = len(parts) > 1 or not is_complete(parts[0])
    if keep_parts and parts[0] == out / "run.mcap":
        first = out / "run.part1.mcap"
        os.replace(parts[0], first)
        parts[0] = first
    for p in parts:
        if is_complete(p):
            readable.append(p)
            continue
        fixed = p.with_name(p.stem + ".recovered.mcap")
        res = recover(str(p), str(fixed))
        said.append(f"{p.name} was cut off (its recorder died): recovered {res.messages} messages into {fixed.name}")
        readable.append(fixed)
    tmp = out / "run.mcap.tmp"
    n = _merge(readable, events, t0_wall_s, tmp, [p.name for p in parts])
    os.replace(tmp, out / "run.mcap")
    for p in readable:
        if p.name.endswith(".recovered.mcap"):
            p.unlink()
    said.append(f"run.mcap: {n} messages from {len(parts)} part(s) ({', '.join(p.name for p in parts)}) and "
                f"{len(events)} launcher event(s)")
    return said


def _merge(parts: list[pathlib.Path], events: list[Event], t0_wall_s: float | None, dst: pathlib.Path,
           names: list[str]) -> int:
    """Write ``dst`` from every message and metadata record of ``parts`` plus ``events``; the message count."""
    count = 0
    seen_meta: set[tuple[str, str]] = set()
    with open(dst, "wb") as out:
        w = Writer(out, compression=CompressionType.ZSTD)
        w.start(profile="", library="dualbeacon sitl (parts merged by the launcher)")
        schema_ids: dict[tuple[str, str, bytes], int] = {}
        channel_ids: dict[tuple[str, str, int], int] = {}
        for path in parts:
            with open(path, "rb") as f:
                reader = make_reader(f)
                for m in reader.iter_metadata():
                    key = (m.name, json.dumps(dict(m.metadata), sort_keys=True))
                    if key not in seen_meta:
                        seen_meta.add(key)
                        w.add_metadata(m.name, dict(m.metadata))
                local: dict[int, int] = {}
                for schema, channel, message in reader.iter_messages(log_time_order=False):
                    cid = local.get(channel.id)
                    if cid is None:
                        sid = 0
                        if schema is not None:
                            sk = (schema.name, schema.encoding, bytes(schema.data))
                            sid = schema_ids.get(sk) or schema_ids.setdefault(
                                sk, w.register_schema(schema.name, schema.encoding, schema.data))
                        ck = (channel.topic, channel.message_encoding, sid)
                        cid = channel_ids.get(ck)
                        if cid is None:
                            cid = channel_ids[ck] = w.register_channel(channel.topic, channel.message_encoding, sid,
                                                                       dict(channel.metadata))
                        local[channel.id] = cid
                    w.add_message(cid, message.log_time, message.data, message.publish_time, message.sequence)
                    count += 1
        if events:
            name, data = schemas.log()
            sk = (name, "jsonschema", data)
            sid = schema_ids.get(sk) or w.register_schema(name, "jsonschema", data)
            cid = channel_ids.get(("/events", "json", sid)) or w.register_channel("/events", "json", sid, {})
            for e in events:
                t_ns = int(e.wall_s * 1e9)
                msg = fx.log_event(t_ns, e.level, e.text, EVENT_NAME)
                w.add_message(cid, t_ns, json.dumps(msg).encode(), t_ns)
                count += 1
        w.add_metadata(SUPERVISION, {"events": json.dumps([e.as_dict() for e in events]),
                                     "t0_wall_s": repr(t0_wall_s), "parts": json.dumps(names)})
        w.finish()
    return count


def supervision(path: pathlib.Path) -> tuple[list[dict], float | None]:
    """The launcher's events (``Event.as_dict``) and the plant's start [wall s] from a run log; ([], None) if none."""
    try:
        with open(path, "rb") as f:
            for m in make_reader(f).iter_metadata():
                if m.name == SUPERVISION:
                    d = dict(m.metadata)
                    t0 = d.get("t0_wall_s", "None")
                    return json.loads(d.get("events", "[]")), None if t0 == "None" else float(t0)
    except Exception:  # noqa: BLE001 - read_run says what is wrong with a damaged log
        pass
    return [], None
