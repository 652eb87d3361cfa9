"""tools.mcaplog writes real MCAP files that the real mcap reader reads back; signals close them cleanly."""
from __future__ import annotations

import json
import os
import signal
import subprocess
import sys
import textwrap
import time

import jsonschema
import numpy as np
import pytest
from mcap.reader import make_reader

from tools import schemas
from base.errors import LogError
from tools.mcaplog import AsyncMcapLog, McapLog, encode_json

ROOT = os.path.dirname(os.path.dirname(os.path.abspath(__file__)))


def _read(path):
    with open(path, "rb") as f:
        reader = make_reader(f)
        summary = reader.get_summary()
        msgs = [(ch.topic, m.log_time, m.publish_time, json.loads(m.data), sc.name)
                for sc, ch, m in reader.iter_messages(log_time_order=False)]
        meta = {m.name: m.metadata for m in reader.iter_metadata()}
        atts = {a.name: a.data for a in reader.iter_attachments()}
    return summary, msgs, meta, atts


def _state(i):
    return {"timestamp_s": i * 0.005, "x_m": 0.01 * i, "v_m_s": 0.5, "pitch_rad": 0.01, "pitch_rate_rad_s": 0.0,
            "yaw_rad": 0.0, "yaw_rate_rad_s": 0.0, "torque_left_nm": 0.1, "torque_right_nm": -0.1, "fallen": False}


@pytest.mark.parametrize("cls", [McapLog, AsyncMcapLog])
def test_round_trip(tmp_path, cls):
    path = tmp_path / "rt.mcap"
    n = 5000
    with cls(path, chunk_size=64 * 1024) as log:
        cid = log.add_channel("/plant/A/state", *schemas.plant_state())
        assert log.add_channel("/plant/A/state", *schemas.plant_state()) == cid  # idempotent
        log.add_channel("/plant/B/state", *schemas.plant_state())  # same schema name: registered once
        for i in range(n):
            log.write("/plant/A/state", 1_000 + i * 5_000_000, _state(i))
            log.write("/plant/B/state", 1_000 + i * 5_000_000, _state(i), publish_time_ns=7)
        log.write("/robot/A/telemetry", 42, {"timestamp_s": 0.0, "mode": "balance", "extra_field": 3})  # auto channel
        log.metadata("run", {"scenario": "x.yaml", "cars": 3})
        log.attachment("scenario.yaml", b"cars: 3\n", "text/yaml")
    summary, msgs, meta, atts = _read(path)
    assert summary.statistics.message_count == 2 * n + 1
    assert summary.statistics.chunk_count > 3  # small chunks really are small
    assert sorted(c.topic for c in summary.channels.values()) == ["/plant/A/state", "/plant/B/state",
                                                                 "/robot/A/telemetry"]
    assert sorted(s.name for s in summary.schemas.values()) == ["dualbeacon.PlantState", "dualbeacon.Telemetry"]
    for s in summary.schemas.values():
        assert s.encoding == "jsonschema"
        jsonschema.Draft202012Validator.check_schema(json.loads(s.data))
    for c in summary.channels.values():
        assert c.message_encoding == "json" and c.schema_id in summary.schemas
    a = [m for m in msgs if m[0] == "/plant/A/state"]
    assert [m[3] for m in a] == [_state(i) for i in range(n)]
    assert a[10][1] == 1_000 + 10 * 5_000_000 and a[10][2] == a[10][1]
    assert all(m[2] == 7 for m in msgs if m[0] == "/plant/B/state")
    validator = jsonschema.Draft202012Validator(schemas.plant_state()[1])
    for m in a[:50]:
        validator.validate(m[3])
    assert meta["run"] == {"scenario": "x.yaml", "cars": "3"}
    assert atts == {"scenario.yaml": b"cars: 3\n"}
    if cls is AsyncMcapLog:
        assert meta["mcaplog"]["messages_dropped"] == "0"


def _write_mix(log) -> list[tuple[str, int, int, bytes]]:
    """Odd messages through ``log``; returns what was written as (topic, log time, publish time, data)."""
    out = []
    for i in range(4):
        log.add_channel(f"/t{i}", "dualbeacon.PlantState", schemas.plant_state()[1])
    for k in range(3000):
        # log times out of order, repeated, and 0; publish time given or not; empty and large payloads
        t = 0 if k == 5 else 10_000 + 37 * k - (k % 7) * 50
        data = b"" if k % 500 == 3 else (b"x" * 70_000 if k % 997 == 1 else None)
        if data is None:
            pub = None if k % 3 else t + 11
            log.write(f"/t{k % 4}", t, _state(k), pub)
            out.append((f"/t{k % 4}", t, t if pub is None else pub, encode_json(_state(k))))
        else:
            pub = 2**64 - 1 if k % 2 else None
            log.write_encoded(f"/t{(k * 7) % 4}", t, data, pub)
            out.append((f"/t{(k * 7) % 4}", t, t if pub is None else pub, data))
        if k % 1000 == 999:
            log.flush()
        if k == 1500:
            log.metadata("m", {"a": "1"})  # a record between messages (AsyncMcapLog: in queue order)
    return out


@pytest.mark.parametrize("cls", [McapLog, AsyncMcapLog])
@pytest.mark.parametrize("chunk_size,compression", [(512 * 1024, "zstd"), (4096, "lz4"), (1, "none"), (2000, "none")])
def test_odd_messages_read_back_with_their_times_and_statistics(tmp_path, cls, chunk_size, compression):
    """Out-of-order, repeated and zero log times, the largest publish time, empty and 70 kB payloads,
    chunks of every size: each message reads back as written, and the summary counts them all."""
    path = tmp_path / "mix.mcap"
    with cls(path, chunk_size=chunk_size, compression=compression) as log:
        sent = _write_mix(log)
    with open(path, "rb") as f:
        reader = make_reader(f)
        got = [(c.topic, m.log_time, m.publish_time, m.data) for _s, c, m in reader.iter_messages(log_time_order=False)]
        summary = reader.get_summary()
        meta = {m.name: m.metadata for m in reader.iter_metadata()}
    assert got == sent
    st = summary.statistics
    assert st.message_count == 3000 and st.message_start_time == 0
    assert st.message_end_time == max(t for _, t, _, _ in sent)
    assert sum(st.channel_message_counts.values()) == 3000
    assert meta["m"] == {"a": "1"}
    with open(path, "rb") as f:  # a time-ordered read goes through the chunk indexes
        ordered = [m.log_time for _s, _c, m in make_reader(f).iter_messages(log_time_order=True)]
    assert ordered == sorted(t for _, t, _, _ in sent)


def test_nan_becomes_null_and_numpy_encodes():
    out = json.loads(encode_json({"a": float("nan"), "b": float("-inf"), "c": np.float64(1.5), "d": np.int64(3),
                                  "e": np.array([1.0, np.nan]), "f": [float("inf")]}))
    assert out == {"a": None, "b": None, "c": 1.5, "d": 3, "e": [1.0, None], "f": [None]}


def test_close_twice_and_write_after_close(tmp_path):
    for cls in (McapLog, AsyncMcapLog):
        log = cls(tmp_path / f"c_{cls.__name__}.mcap")
        log.write("/events", 1, {"timestamp": {"sec": 0, "nsec": 1}, "level": 2, "message": "m", "name": "n",
                                 "file": "", "line": 0})
        log.close()
        log.close()
        with pytest.raises(LogError):
            log.write("/events", 2, {})


def test_unknown_topic_and_bad_path(tmp_path):
    with McapLog(tmp_path / "u.mcap") as log:
        with pytest.raises(LogError, match="no schema"):
            log.write("/nonsense/topic/x", 1, {})
    with pytest.raises(LogError, match="cannot create"):
        McapLog(tmp_path / "no_such_dir" / "x.mcap")


def test_schema_name_conflict(tmp_path):
    with McapLog(tmp_path / "s.mcap") as log:
        log.add_channel("/a", "my.Schema", {"type": "object"})
        with pytest.raises(LogError, match="different content"):
            log.add_channel("/b", "my.Schema", {"type": "array"})


def test_async_write_does_not_block(tmp_path):
    with AsyncMcapLog(tmp_path / "fast.mcap") as log:
        log.add_channel("/plant/A/state", *schemas.plant_state())
        msg = _state(1)
        t0 = time.perf_counter()
        for i in range(20000):
            log.write("/plant/A/state", i, msg)
        per_write_us = (time.perf_counter() - t0) / 20000 * 1e6
    assert log.dropped == 0
    assert per_write_us < 50  # generous: ~2 us here, the point is no disk wait
    summary, msgs, _, _ = _read(tmp_path / "fast.mcap")
    assert summary.statistics.message_count == 20000


def test_async_counts_drops(tmp_path):
    log = AsyncMcapLog(tmp_path / "drop.mcap", max_queue=1)
    log.add_channel("/plant/A/state", *schemas.plant_state())
    sent = sum(log.write("/plant/A/state", i, _state(i)) for i in range(20000))
    log.close()
    assert sent + log.dropped == 20000
    summary, msgs, meta, _ = _read(tmp_path / "drop.mcap")
    assert summary.statistics.message_count == sent
    assert int(meta["mcaplog"]["messages_dropped"]) == log.dropped


WRITER = textwrap.dedent("""
    import sys, time
    sys.path.insert(0, {root!r})
    from tools.mcaplog import McapLog, AsyncMcapLog, install_signal_close
    from tools import schemas
    cls = {{"sync": McapLog, "async": AsyncMcapLog}}[sys.argv[2]]
    log = cls(sys.argv[1], chunk_size=32 * 1024)
    install_signal_close(log)
    log.add_channel("/plant/A/state", *schemas.plant_state())
    i = 0
    try:
        while True:
            log.write("/plant/A/state", i, {{"timestamp_s": i * 1e-3, "x_m": float(i), "v_m_s": 0.0,
                       "pitch_rad": 0.0, "pitch_rate_rad_s": 0.0, "yaw_rad": 0.0, "yaw_rate_rad_s": 0.0,
                       "torque_left_nm": 0.0, "torque_right_nm": 0.0, "fallen": False}})
            i += 1
            if i == 2000:
                print("ready", flush=True)
            if i % 50 == 0:
                time.sleep(0.001)
    except KeyboardInterrupt:
        sys.exit(130)
""")


@pytest.mark.parametrize("mode", ["sync", "async"])
@pytest.mark.parametrize("sig,code", [(signal.SIGTERM, 143), (signal.SIGINT, 130)])
def test_signal_closes_file(tmp_path, mode, sig, code):
    path = tmp_path / "sig.mcap"
    proc = subprocess.Popen([sys.executable, "-c", WRITER.format(root=ROOT), str(path), mode],
                            stdout=subprocess.PIPE, text=True)
    assert proc.stdout.readline().strip() == "ready"
    time.sleep(0.2)
    proc.send_signal(sig)
    assert proc.wait(20) == code
    summary, msgs, _, _ = _read(path)  # make_reader needs the summary: the file was finished
    assert summary is not None and summary.statistics.message_count == len(msgs) >= 2000
    xs = [m[3]["x_m"] for m in msgs]
    assert xs == [float(i) for i in range(len(xs))]  # nothing torn, nothing missing


def test_async_many_producer_threads(tmp_path):
    import threading

    path = tmp_path / "threads.mcap"
    log = AsyncMcapLog(path)
    n = 5000

    def producer(k):
        for i in range(n):
            # each thread creates topics on the fly, racing the others for the same new topics
            log.write(f"/plant/{'ABCD'[i % 4]}/state", i, _state(i))
            log.write(f"/robot/T{k}/telemetry", i, {"timestamp_s": 0.0, "mode": "balancing", "i": i})

    threads = [threading.Thread(target=producer, args=(k,)) for k in range(4)]
    for t in threads:
        t.start()
    for t in threads:
        t.join()
    log.close()
    assert log.error is None and log.dropped == 0
    summary, msgs, meta, _ = _read(path)
    assert summary.statistics.message_count == 8 * n
    names = {c.topic: summary.schemas[c.schema_id].name for c in summary.channels.values()}
    assert names == {**{f"/plant/{c}/state": "dualbeacon.PlantState" for c in "ABCD"},
                     **{f"/robot/T{k}/telemetry": "dualbeacon.Telemetry" for k in range(4)}}
    for k in range(4):
        assert [m[3]["i"] for m in msgs if m[0] == f"/robot/T{k}/telemetry"] == list(range(n))


TOPICS = ["/plant/A/state", "/robot/A/telemetry", "/robot/B/beacon", "/robot/A/imu", "/robot/A/motor_cmd",
          "/robot/A/encoders", "/robot/A/motor_status", "/robot/A/heartbeat", "/robot/A/something_else",
          "/can/vcan0", "/can/decode_errors", "/reference", "/formation/gaps", "/events", "/viz/scene", "/tf"]


@pytest.mark.parametrize("topic", TOPICS)
def test_every_topic_has_a_valid_json_schema(topic):
    name, schema = schemas.schema_for_topic(topic)
    s = json.loads(schema) if isinstance(schema, bytes) else schema
    jsonschema.Draft202012Validator.check_schema(s)
    assert s.get("title") == name
    if name.startswith("dualbeacon."):
        assert "timestamp_s" in s["required"] and "version" in s["properties"]


def test_dbc_schemas_have_every_signal():
    from hal import codec

    for m in codec.DB.messages:
        kind = schemas.KIND_BY_MESSAGE[m.name]
        name, s = schemas.schema_for_topic(f"/robot/A/{kind}")
        assert {sig.name for sig in m.signals} <= set(s["properties"]), name


def test_uncaught_exception_still_finishes_the_file(tmp_path):
    path = tmp_path / "exc.mcap"
    code = textwrap.dedent(f"""
        import sys; sys.path.insert(0, {ROOT!r})
        from tools.mcaplog import AsyncMcapLog
        log = AsyncMcapLog({str(path)!r})
        for i in range(100):
            log.write("/events", i, {{"timestamp": {{"sec": 0, "nsec": i}}, "level": 2, "message": "m",
                                     "name": "n", "file": "", "line": 0}})
        raise RuntimeError("boom")
    """)
    proc = subprocess.run([sys.executable, "-c", code], capture_output=True, text=True, timeout=30)
    assert proc.returncode == 1 and "boom" in proc.stderr
    summary, msgs, _, _ = _read(path)
    assert summary.statistics.message_count == 100


def test_formation_gaps_message_is_consecutive_cars_with_their_errors() -> None:
    """One builder for sim and the recorder: consecutive cars in scenario order (the layout's plot
    paths), a car without a position leaves its pairs out, a pair without offsets has no error,
    and the message validates against the channel's schema."""
    import jsonschema

    from tools.schemas import formation_gaps, formation_gaps_message

    m = formation_gaps_message(2.5, ["A", "B", "C"], {"A": 3.0, "B": 1.0, "C": 0.5}, {"A": 2.0, "B": 0.0, "C": 0.0})
    assert m == {"timestamp_s": 2.5, "gap_A_B_m": 2.0, "error_A_B_m": 0.0, "gap_B_C_m": 0.5, "error_B_C_m": 0.5}
    jsonschema.validate(m, formation_gaps()[1])
    # with the ids, the schema names those four fields (what Foxglove lists for the topic) and still validates
    named = formation_gaps(["A", "B", "C"])[1]
    fields = sorted(k for k in named["properties"] if k not in ("timestamp_s", "version"))
    assert fields == sorted(k for k in m if k != "timestamp_s")
    jsonschema.validate(m, named)
    with pytest.raises(jsonschema.ValidationError):
        jsonschema.validate({**m, "gap_A_B_m": "far"}, named)
    m = formation_gaps_message(1.0, ["A", "B", "C"], {"A": 3.0, "B": None, "C": 0.5}, {"A": 2.0})
    assert m == {"timestamp_s": 1.0}
    m = formation_gaps_message(1.0, ["A", "B"], {"A": 3.0, "B": 1.0}, {"A": 2.0})
    assert m == {"timestamp_s": 1.0, "gap_A_B_m": 2.0}
