"""dualbeacon log recover / info / export on real MCAP files (SIGKILLed writers, python-can readers)."""
from __future__ import annotations

import json
import os
import signal
import struct
import subprocess
import sys
import textwrap
import time

import can
import pytest
import zstandard
from mcap.reader import make_reader

from tools import cmd_log, schemas
from tools.cli import main as cli_main
from base.errors import LogError
from tools.mcaplog import McapLog

ROOT = os.path.dirname(os.path.dirname(os.path.abspath(__file__)))


# ----------------------------------------------------------------- an independent chunk scanner
def complete_chunk_messages(path):
    """Messages (x_m values, per chunk) of every chunk record that is complete in ``path``.

    Written from the MCAP spec, independently of tools.cmd_log and of the mcap library.
    """
    data = open(path, "rb").read()
    assert data[:8] == b"\x89MCAP0\r\n"
    pos, chunks = 8, []
    while pos + 9 <= len(data):
        op, length = data[pos], struct.unpack_from("<Q", data, pos + 1)[0]
        body = pos + 9
        if body + length > len(data):
            break
        if op == 0x06:  # Chunk
            p = body + 8 + 8 + 8 + 4  # start, end, uncompressed_size, uncompressed_crc
            clen = struct.unpack_from("<I", data, p)[0]
            comp = data[p + 4:p + 4 + clen].decode()
            p += 4 + clen
            rlen = struct.unpack_from("<Q", data, p)[0]
            raw = data[p + 8:p + 8 + rlen]
            if comp == "zstd":
                raw = zstandard.ZstdDecompressor().decompress(raw, max_output_size=1 << 28)
            msgs, q = [], 0
            while q < len(raw):
                rop, rl = raw[q], struct.unpack_from("<Q", raw, q + 1)[0]
                if rop == 0x05:  # Message: channel u16, sequence u32, log_time u64, publish_time u64, data
                    msgs.append(json.loads(raw[q + 9 + 2 + 4 + 8 + 8:q + 9 + rl])["x_m"])
                q += 9 + rl
            chunks.append(msgs)
        pos = body + length
    return chunks


def _messages(path):
    with open(path, "rb") as f:
        r = make_reader(f)
        assert r.get_summary() is not None
        return [json.loads(m.data) for _s, _c, m in r.iter_messages()]


def _state(i):
    return {"timestamp_s": i * 1e-3, "x_m": float(i), "v_m_s": 0.0, "pitch_rad": 0.0, "pitch_rate_rad_s": 0.0,
            "yaw_rad": 0.0, "yaw_rate_rad_s": 0.0, "torque_left_nm": 0.0, "torque_right_nm": 0.0, "fallen": False}


KILLED = textwrap.dedent("""
    import sys, time
    sys.path.insert(0, {root!r})
    from tools.mcaplog import McapLog, AsyncMcapLog
    from tools import schemas
    cls = {{"sync": McapLog, "async": AsyncMcapLog}}[sys.argv[2]]
    log = cls(sys.argv[1], chunk_size=16 * 1024)
    log.metadata("run", {{"scenario": "kill-test"}})
    log.add_channel("/plant/A/state", *schemas.plant_state())
    i = 0
    while True:
        log.write("/plant/A/state", i * 1000, {{"timestamp_s": i * 1e-3, "x_m": float(i), "v_m_s": 0.0,
                   "pitch_rad": 0.0, "pitch_rate_rad_s": 0.0, "yaw_rad": 0.0, "yaw_rate_rad_s": 0.0,
                   "torque_left_nm": 0.0, "torque_right_nm": 0.0, "fallen": False}})
        i += 1
        if i == 3000:
            print("ready", flush=True)
        if i % 100 == 0:
            time.sleep(0.001)
""")


def _send_through_tap(tx, tap, frames, timeout_s: float = 10.0) -> None:
    """Send ``frames`` on ``tx``, wait (bounded) until the recorder's CAN tap has taken them all, stop both."""
    for f in frames:
        tx.send(f)
    deadline = time.monotonic() + timeout_s
    while tap.frames < len(frames) and time.monotonic() < deadline:
        time.sleep(0.01)
    tap.stop()
    tx.close()


@pytest.mark.parametrize("mode", ["sync", "async"])
def test_recover_after_sigkill(tmp_path, mode):
    broken, fixed = tmp_path / "broken.mcap", tmp_path / "fixed.mcap"
    proc = subprocess.Popen([sys.executable, "-c", KILLED.format(root=ROOT), str(broken), mode],
                            stdout=subprocess.PIPE, text=True)
    assert proc.stdout.readline().strip() == "ready"
    time.sleep(0.5)
    proc.send_signal(signal.SIGKILL)
    proc.wait(10)
    with pytest.raises(LogError, match="recover"):
        cmd_log.info(str(broken))
    chunks = complete_chunk_messages(broken)
    expected = [x for c in chunks for x in c]
    assert len(chunks) >= 3 and len(expected) >= 3000
    res = cmd_log.recover(str(broken), str(fixed))
    assert not res.complete and res.chunks == len(chunks)
    got = [m["x_m"] for m in _messages(fixed)]
    assert got == expected  # every message of every complete chunk, in order
    assert got == [float(i) for i in range(len(got))]  # and they are a gap-free prefix
    assert res.metadata == 1
    assert cmd_log.info(str(fixed))["messages"] == len(expected)


def test_recover_at_every_kind_of_cut(tmp_path):
    full = tmp_path / "full.mcap"
    with McapLog(full, chunk_size=8 * 1024) as log:
        log.add_channel("/plant/A/state", *schemas.plant_state())
        for i in range(3000):
            log.write("/plant/A/state", i, _state(i))
    data = full.read_bytes()
    for cut in [len(data), len(data) - 1, len(data) // 2, len(data) // 3 + 7, 2000, 100, 9]:
        part = tmp_path / f"cut{cut}.mcap"
        part.write_bytes(data[:cut])
        out = tmp_path / f"fixed{cut}.mcap"
        res = cmd_log.recover(str(part), str(out))
        expected = [x for c in complete_chunk_messages(part) for x in c]
        if cut >= len(data) - 1:
            expected = [float(i) for i in range(3000)]  # every chunk is there, the summary is not
        got = [m["x_m"] for m in _messages(out)]
        assert got == expected, cut
        assert res.complete == (cut > len(data) - 8)  # the footer record is whole (magic may be torn)
        assert res.bytes_in == cut and res.bytes_used <= cut
        if res.bytes_used >= 8:  # bytes_used ends the last whole record: a file cut there recovers the same
            again = tmp_path / f"again{cut}.mcap"
            again.write_bytes(data[:res.bytes_used])
            res2 = cmd_log.recover(str(again), str(tmp_path / f"fixed_again{cut}.mcap"))
            assert (res2.messages, res2.bytes_used) == (res.messages, res.bytes_used), cut


def test_recover_errors(tmp_path):
    with pytest.raises(LogError, match="no such file"):
        cmd_log.recover(str(tmp_path / "missing.mcap"), str(tmp_path / "o.mcap"))
    junk = tmp_path / "junk.mcap"
    junk.write_bytes(b"hello world, not mcap")
    with pytest.raises(LogError, match="not an MCAP"):
        cmd_log.recover(str(junk), str(tmp_path / "o.mcap"))
    with pytest.raises(LogError, match="not an MCAP"):
        cmd_log.info(str(junk))
    with pytest.raises(LogError, match="no such file"):
        cmd_log.info(str(tmp_path / "missing.mcap"))


def _can_log(path, n=300):
    frames = []
    t0 = 1_765_000_000.0
    with McapLog(path) as log:
        for i in range(n):
            ext = i % 7 == 0
            d = bytes((i + k) % 256 for k in range(i % 9))
            f = {"timestamp_s": t0 + i * 0.001, "channel": "vcan0", "arbitration_id": (0x1ABCDE0 + i) if ext else (i * 37) % 0x7FF,
                 "is_extended_id": ext, "is_error_frame": False, "is_remote_frame": i % 50 == 3, "dlc": len(d),
                 "data_hex": d.hex(), "data": list(d)}
            if f["is_remote_frame"]:
                f["data"], f["data_hex"], f["dlc"] = [], "", 0  # candump .log cannot carry an RTR's DLC
            frames.append(f)
            log.write("/can/vcan0", int(f["timestamp_s"] * 1e9), f)
            if i % 10 == 0:
                log.write("/plant/A/state", int(f["timestamp_s"] * 1e9), _state(i))
        log.write("/can/decode_errors", int(t0 * 1e9), {"timestamp_s": t0, "arbitration_id": 1, "reason": "crc",
                                                         "errors_total": 1})
    return frames


@pytest.mark.parametrize("ext", [".log", ".asc", ".blf", ".csv"])
def test_export_can_round_trips_through_python_can(tmp_path, ext):
    src = tmp_path / "can.mcap"
    frames = _can_log(src)
    out = tmp_path / f"out{ext}"
    assert cli_main(["log", "export", str(src), "--can", str(out)]) == 0
    back = list(can.LogReader(str(out)))
    assert len(back) == len(frames)
    t_first = back[0].timestamp
    for f, m in zip(frames, back):
        assert m.arbitration_id == f["arbitration_id"]
        assert m.is_extended_id == f["is_extended_id"]
        assert m.is_remote_frame == f["is_remote_frame"]
        if not f["is_remote_frame"]:
            assert bytes(m.data) == bytes(f["data"])
        assert m.dlc == f["dlc"]
        # relative timing survives (ASC stores times relative to its start)
        assert m.timestamp - t_first == pytest.approx(f["timestamp_s"] - frames[0]["timestamp_s"], abs=2e-5)


def test_export_bad_suffix(tmp_path):
    src = tmp_path / "can.mcap"
    _can_log(src, 5)
    with pytest.raises(LogError, match="unsupported"):
        cmd_log.export_can(str(src), str(tmp_path / "x.mf4"))


def test_info_table(tmp_path, capsys):
    src = tmp_path / "info.mcap"
    _can_log(src)
    with McapLog(tmp_path / "dummy.mcap"):
        pass
    d = cmd_log.info(str(src))
    by = {c["topic"]: c for c in d["channels"]}
    assert by["/can/vcan0"]["messages"] == 300 and by["/can/vcan0"]["schema"] == "dualbeacon.CanFrame"
    assert by["/plant/A/state"]["messages"] == 30
    assert d["messages"] == 331 and d["duration_s"] == pytest.approx(0.299, abs=1e-6)
    assert cli_main(["log", "info", str(src)]) == 0
    out = capsys.readouterr().out
    assert "/can/vcan0" in out and "dualbeacon.CanFrame" in out and "duration:" in out
    assert cli_main(["log", "info", str(tmp_path / "nope.mcap")]) == 1
    assert "no such file" in capsys.readouterr().err


# ----------------------------------------------------------------- replay
def test_replay_reproduces_frame_sequence(tmp_path):
    import threading

    from hal.bus import CanConfig, open_bus

    src = tmp_path / "replay.mcap"
    frames = []
    t0 = 1_765_000_000.0
    with McapLog(src) as log:
        for i in range(200):
            d = bytes((i * 3 + k) % 256 for k in range(8))
            ts = t0 + i * 0.005 + (0.004 if i % 10 == 9 else 0.0)  # uneven spacing
            f = {"timestamp_s": ts, "channel": "vcan0", "arbitration_id": ((i % 3 + 1) << 5) | (i % 4 + 1),
                 "is_extended_id": False, "is_error_frame": False, "is_remote_frame": False, "dlc": 8,
                 "data_hex": d.hex(), "data": list(d)}
            frames.append(f)
            log.write("/can/vcan0", int(ts * 1e9), f)
        log.write("/can/vcan0", int((t0 + 2) * 1e9), {**frames[0], "timestamp_s": t0 + 0.999, "is_error_frame": True,
                                                       "arbitration_id": 0x40})
    rx = open_bus(CanConfig(interface="virtual", channel="replay_test"))
    got = []

    def receive():
        deadline = time.monotonic() + 20
        while len(got) < len(frames) and time.monotonic() < deadline:
            f = rx.recv(0.1)
            if f is not None:
                got.append((time.perf_counter(), f))

    th = threading.Thread(target=receive)
    th.start()
    try:
        assert cli_main(["replay", str(src), "--bus", "virtual:replay_test", "--speed", "2"]) == 0
        th.join(20)
    finally:
        rx.close()
    assert [(f.arbitration_id, bytes(f.data)) for _t, f in got] == [(f["arbitration_id"], bytes(f["data"]))
                                                                   for f in frames]
    # timing: each frame near its scheduled (log time / 2) offset from the first (the virtual bus stamps
    # each frame when it is sent). Two shared cores, possibly loaded by other work: the bounds allow
    # scheduler hiccups, while the span check shows the schedule holds overall (no bursting, no drift).
    start = got[0][1].timestamp_s
    offsets = [(g.timestamp_s - start) - (f["timestamp_s"] - t0) / 2 for (_t, g), f in zip(got, frames)]
    # never ahead of the schedule (that is the player's job, whatever the load) ...
    assert min(offsets) > -1e-3, min(offsets)
    # ... and not falling behind it: the median frame is on time, and the whole log took as long as it should
    assert sorted(offsets)[len(offsets) // 2] < 10e-3
    span = got[-1][1].timestamp_s - start
    assert span == pytest.approx((frames[-1]["timestamp_s"] - t0) / 2, abs=0.03)  # 0.4995 s at --speed 2


def test_replay_errors(tmp_path, capsys):
    src = tmp_path / "r.mcap"
    _can_log(src, 3)
    assert cli_main(["replay", str(tmp_path / "missing.mcap"), "--bus", "virtual:x"]) == 1
    assert "no such file" in capsys.readouterr().err


@pytest.mark.parametrize("value", ["-3", "20", "low"])
def test_record_refuses_a_bad_niceness(tmp_path, capsys, value):
    with pytest.raises(SystemExit) as exc:
        cli_main(["record", "--out", str(tmp_path / "r.mcap"), "--nice", value])
    assert exc.value.code == 2
    assert "--nice: expected an integer 0..19" in capsys.readouterr().err
    assert not (tmp_path / "r.mcap").exists()


def _read_all(path):
    with open(path, "rb") as f:
        r = make_reader(f)
        summary = r.get_summary()
        msgs = [(ch.topic, sc, json.loads(m.data)) for sc, ch, m in r.iter_messages()]
        meta = {m.name: dict(m.metadata) for m in r.iter_metadata()}
    return summary, msgs, meta


def test_recorder_logs_each_ground_truth_step_when_the_plant_sampled_it(tmp_path):
    """The plant sends its ground truth a few steps a message; each step is logged at its own sample time
    (up to a batch before the message arrived), never after the arrival (a clock that is ahead)."""
    from comms import messages as zm
    from tools.mcaplog import AsyncMcapLog
    from tools.recorder import Recorder

    path = tmp_path / "truth.mcap"
    log = AsyncMcapLog(path)
    rec = Recorder(log, robots={1: "A"}, offsets_m={"A": 0.0}, order=["A"])
    arrival_ns = 1_800_000_000_000_000_000
    t = arrival_ns * 1e-9
    car = zm.CarTruth("A", 0.5, 0.5, 0.0, 0.0, 0.0, 0.0, 0.0, 0.0)
    sampled = (t - 0.015, t - 0.010, t - 0.005, t + 3.0)   # the last one on a clock 3 s ahead
    steps = tuple(zm.PlantTruth(0.005 * k, k, (car,)) for k in range(4))
    rec.on_zenoh(zm.plant_key("fleet0"), zm.encode_plant_truth_batch(zm.PlantTruthBatch(t, steps, sampled)),
                 arrival_ns)
    s = rec.finish()
    log.close()
    assert s["plant_gaps_total"] == 0 and s["zenoh_per_sender"]["plant"]["received"] == 4
    with open(path, "rb") as f:
        got = [(m.log_time, json.loads(m.data)["timestamp_s"]) for _s, ch, m in make_reader(f).iter_messages()
               if ch.topic == "/plant/A/state"]
    assert [ts for _, ts in got] == [0.0, 0.005, 0.01, 0.015]
    want = [int(x * 1e9) for x in sampled[:3]] + [arrival_ns]
    assert [lt for lt, _ in got] == want


def test_recorder_logs_decodes_and_counts_losses(tmp_path):
    import jsonschema

    from comms import messages as zm
    from hal import codec
    from hal.bus import CanConfig, open_bus
    from hal.frames import (EncoderSample, FaultFlags, DriverState, Heartbeat, ImuSample, MotorCommand,
                            MotorStatus, NodeRole)
    from tools.mcaplog import AsyncMcapLog
    from tools.recorder import CanTap, Recorder

    path = tmp_path / "rec.mcap"
    log = AsyncMcapLog(path)
    rec = Recorder(log, robots={1: "A", 2: "B"}, offsets_m={"A": 0.0, "B": -1.0}, order=["A", "B"])
    tx = open_bus(CanConfig(interface="virtual", channel="rec_test"))
    tap = CanTap(open_bus(CanConfig(interface="virtual", channel="rec_test")), rec)
    tap.start()
    sent = []
    for k in range(40):
        for node in (1, 2):
            counter = k % 16
            if node == 2 and k == 20:
                continue  # B loses one Imu, MotorCommand and Encoders frame: 3 counters jump by 2
            sent.append(codec.encode(ImuSample(node, 0.01 * k, 0.0, 0.1, 9.8), counter))
            sent.append(codec.encode(MotorCommand(node, 0.5, -0.5, True), counter))
            sent.append(codec.encode(EncoderSample(node, 100 * k, -100 * k), counter))
    sent.append(codec.encode(MotorStatus(1, DriverState.ARMED)))
    sent.append(codec.encode(MotorStatus(1, DriverState.FAULT, FaultFlags.OVERCURRENT)))
    sent.append(codec.encode(Heartbeat(2, NodeRole.IMU, 1, 1234)))
    bad = codec.encode(ImuSample(1, 0.0, 0.0, 0.0, 9.8), 0)
    sent.append(type(bad)(bad.arbitration_id, bytes([bad.data[0] ^ 0xFF]) + bad.data[1:]))  # bad CRC
    sent.append(type(bad)(0x7E0 | 0x1B, b"\x00"))  # unknown command
    _send_through_tap(tx, tap, sent)
    # Zenoh side, fed directly with real payloads
    now = time.time()
    for seq in [0, 1, 2, 4, 5]:  # A's beacon 3 is lost
        key = zm.beacon_key("fleet0", "A")
        rec.on_zenoh(key, zm.encode_beacon(zm.Beacon(now + seq * 0.02, "A", seq, 0.1 * seq, 0.5, 0.1 * seq, 0.5)))
    rec.on_zenoh(zm.beacon_key("fleet0", "B"), zm.encode_beacon(zm.Beacon(now, "B", 7, -1.0, 0.5, 0.0, 0.5)))
    rec.on_zenoh(zm.telemetry_key("fleet0", "B"), zm.encode_telemetry(zm.Telemetry(
        now, "B", 0, zm.SafetyMode.BALANCING, (), {"est_pitch_rad": 0.02, "desired_x_m": -1.0})))
    rec.on_zenoh(zm.telemetry_key("fleet0", "B"), zm.encode_telemetry(zm.Telemetry(
        now, "B", 1, zm.SafetyMode.DEGRADED, ("A",), {"est_pitch_rad": 0.03, "desired_x_m": -1.0})))
    rec.on_zenoh(zm.reference_key("fleet0"), zm.encode_reference(zm.Reference(now, 0, 0.0, 0.5)))
    rec.on_zenoh(zm.beacon_key("fleet0", "A"), b"garbage")
    rec.on_plant_state("A", {"timestamp_s": now, "x_m": 0.5, "v_m_s": 0.5, "pitch_rad": 0.01,
                             "pitch_rate_rad_s": 0.0, "yaw_rad": 0.0, "yaw_rate_rad_s": 0.0, "torque_left_nm": 0.0,
                             "torque_right_nm": 0.0, "fallen": False})
    steps = tuple(zm.PlantTruth(0.005 * seq, seq, tuple(zm.CarTruth(rid, x, 0.5, 0.01 * seq, 0.0, 0.0, 0.0, 0.1, 0.1,
                                                                    rid == "B") for rid, x in (("A", 0.5), ("B", -1.0))))
                  for seq in (0, 2))   # the plant's ground truth of the whole fleet; step 1 is lost
    rec.on_zenoh(zm.plant_key("fleet0"), zm.encode_plant_truth_batch(zm.PlantTruthBatch(now, steps, (now, now))))
    rec.tick()
    s = rec.finish()
    log.close()

    assert s["plant_gaps_total"] == 1 and s["zenoh_per_sender"]["plant"] == {"received": 2, "gaps": 1, "repeats": 0}
    assert s["can_frames_total"] == len(sent) and tap.frames == len(sent)
    assert s["can_counter_gaps_total"] == 3 and s["can_per_node"]["B"]["counter_gaps"] == 3
    assert s["can_per_node"]["A"]["counter_gaps"] == 0
    assert s["can_decode_errors"] == {"bad_crc": 1, "unknown_id": 1}
    assert s["beacon_gaps_total"] == 1 and s["zenoh_per_sender"]["beacon/A"]["gaps"] == 1
    assert s["zenoh_rejected_total"] == 1 and s["lost_total"] == 5  # 3 CAN + 1 beacon + 1 ground truth

    summary, msgs, meta = _read_all(path)
    topics = {c.topic for c in summary.channels.values()}
    assert {"/can/rec_test", "/robot/A/imu", "/robot/B/imu", "/robot/A/motor_cmd", "/robot/A/encoders",
            "/robot/A/motor_status", "/robot/B/heartbeat", "/can/decode_errors", "/robot/A/beacon",
            "/robot/B/telemetry", "/reference", "/plant/A/state", "/viz/scene", "/tf", "/formation/gaps",
            "/events"} <= topics
    raw = [m for t, _s, m in msgs if t == "/can/rec_test"]
    assert [(m["arbitration_id"], bytes(m["data"])) for m in raw] == [(f.arbitration_id, f.data) for f in sent]
    imu_b = [m for t, _s, m in msgs if t == "/robot/B/imu"]
    assert len(imu_b) == 39 and imu_b[1]["gyro_pitch_rad_s"] == pytest.approx(0.01, abs=0.002)
    assert imu_b[0]["message"] == "Imu" and "counter" in imu_b[0]
    events = [m["message"] for t, _s, m in msgs if t == "/events"]
    assert any("1 frame(s) missing" in e for e in events)
    assert any("beacon/A: 1 message(s) missing" in e for e in events)
    assert any("B: degraded, stale neighbours A" in e for e in events)
    assert any("faults overcurrent" in e for e in events)
    assert any("B: mode balancing -> degraded" in e for e in events)
    ls = meta["loss_summary"]
    assert ls["can_counter_gaps_total"] == "3" and ls["beacon_gaps_total"] == "1" and ls["mcap_dropped"] == "0"
    truth_b = [m for t, _s, m in msgs if t == "/plant/B/state"]
    assert [(m["timestamp_s"], m["pitch_rad"], m["fallen"]) for m in truth_b] == [(0.0, 0.0, True), (0.01, 0.02, True)]
    gaps = [m for t, _s, m in msgs if t == "/formation/gaps"][0]
    assert gaps["gap_A_B_m"] == pytest.approx(0.5 - (-1.0))
    assert gaps["error_A_B_m"] == pytest.approx(1.5 - 1.0)
    # every message validates against its channel's schema
    validators = {}
    for t, sc, m in msgs:
        if sc.name not in validators:
            validators[sc.name] = jsonschema.Draft202012Validator(json.loads(sc.data))
        validators[sc.name].validate(m)


@pytest.mark.netns
def test_recorder_tap_survives_a_malformed_datagram(tmp_path, private_netns):
    """On udp_multicast anything can send to a CAN id's group. The recorder's tap counts a datagram that
    is no frame, keeps every frame around it and reports the count in its loss summary."""
    import socket

    from hal import codec
    from hal.bus import CanConfig, id_group, open_bus
    from hal.frames import ImuSample
    from tools.mcaplog import AsyncMcapLog
    from tools.recorder import CanTap, Recorder

    cfg = CanConfig("udp_multicast", "239.74.163.2", options={"port": 44100 + os.getpid() % 1000})
    log = AsyncMcapLog(tmp_path / "rec.mcap")
    rec = Recorder(log, robots={1: "A"})
    tap = CanTap(open_bus(cfg), rec)
    tap.start()
    tx = open_bus(cfg)
    frames = [codec.encode(ImuSample(1, 0.01 * k, 0.0, 0.1, 9.8), k % 16) for k in range(6)]
    for f in frames[:3]:
        tx.send(f)
    with socket.socket(socket.AF_INET, socket.SOCK_DGRAM) as raw:
        raw.setsockopt(socket.IPPROTO_IP, socket.IP_MULTICAST_TTL, 1)
        raw.sendto(b"garbage", (id_group(cfg.channel, frames[0].arbitration_id), int(cfg.options["port"])))
    for f in frames[3:]:
        tx.send(f)
    deadline = time.monotonic() + 10.0
    while tap.frames < len(frames) and time.monotonic() < deadline:
        time.sleep(0.01)
    tap.stop()
    tx.close()
    summary = rec.finish()
    log.close()
    assert tap.error is None
    assert tap.frames == len(frames)
    assert summary["can_malformed_total"] == 1
    assert summary["can_counter_gaps_total"] == 0 and summary["lost_total"] == 0


@pytest.mark.parametrize("poll_s", [0.0, 0.005])
def test_recorder_decoded_frames_are_cantools_values(tmp_path, poll_s):
    """Every /robot/<id>/<kind> message is the header plus cantools' own decode of its raw frame, in order."""
    from hal import codec
    from hal.bus import CanConfig, open_bus
    from hal.frames import DriverState, EncoderSample, FaultFlags, Heartbeat, ImuSample, MotorCommand, MotorStatus, NodeRole
    from tools.mcaplog import AsyncMcapLog
    from tools.recorder import CanTap, Recorder

    path = tmp_path / "dec.mcap"
    log = AsyncMcapLog(path)
    rec = Recorder(log, robots={1: "A", 7: "B"})
    chan = f"rec_dec_{int(poll_s * 1e3)}"
    tx = open_bus(CanConfig(interface="virtual", channel=chan))
    tap = CanTap(open_bus(CanConfig(interface="virtual", channel=chan)), rec, poll_s=poll_s)
    tap.start()
    sent = []
    for k in range(60):
        for node in (1, 7, 9):
            sent.append(codec.encode(ImuSample(node, 0.013 * k - 0.4, -0.002 * k, 9.81 - 0.1 * k, -k * 0.3), k))
            sent.append(codec.encode(MotorCommand(node, 0.25 * k - 7, 3.1 - 0.11 * k, k % 3 == 0), k))
            sent.append(codec.encode(EncoderSample(node, 12345 * k - 2**23, -999 * k), k))
            sent.append(codec.encode(MotorStatus(node, DriverState(k % 4), FaultFlags(k % 64), 0.01 * k, -0.3, 12.6)))
            sent.append(codec.encode(Heartbeat(node, NodeRole(k % 4), 1, 1000 * k)))
    _send_through_tap(tx, tap, sent)
    rec.finish()
    log.close()
    assert tap.frames == len(sent)
    with open(path, "rb") as f:
        msgs = [(c.topic, json.loads(m.data)) for _s, c, m in make_reader(f).iter_messages(log_time_order=False)]
    raw = [m for t, m in msgs if t == f"/can/{chan}"]
    decoded = [m for t, m in msgs if t.startswith("/robot/")]
    assert len(raw) == len(decoded) == len(sent)
    for r, d in zip(raw, decoded):
        dbm = codec.DB.get_message_by_frame_id(r["arbitration_id"] & codec.COMMAND_MASK)
        want = {"timestamp_s": r["timestamp_s"], "arbitration_id": r["arbitration_id"], "message": dbm.name,
                **dbm.decode(bytes(r["data"]), decode_choices=False)}
        if dbm.name.startswith("Heartbeat"):
            want["node"] = schemas.HEARTBEAT_NODE[dbm.name]
        assert list(d.items()) == list(json.loads(json.dumps(want)).items())  # same keys, order and values


@pytest.mark.parametrize("poll_s", [0.0, 0.005])
def test_zenoh_tap_takes_every_sample(poll_s):
    """ZenohTap, batched (FIFO + its own thread) or in Zenoh's callback: every sample, in order, nothing lost."""
    from comms import messages as zm
    from comms.session import ZenohConfig, free_port, open_session
    from tools.recorder import Recorder, ZenohTap

    class _Log:  # the recorder's log API, keeping the messages
        dropped = 0

        def __init__(self):
            self.msgs = []

        def add_channel(self, *_a, **_k):
            return 0

        def write(self, topic, t_ns, message, publish_time_ns=None):
            self.msgs.append((topic, dict(message)))
            return True

        def metadata(self, *_a):
            pass

    log = _Log()
    rec = Recorder(log)
    sess = open_session(ZenohConfig(listen=[f"tcp/127.0.0.1:{free_port()}"]))
    tap = ZenohTap(sess, "ftap", rec, poll_s=poll_s)
    pub = sess.declare_publisher(zm.beacon_key("ftap", "A"))
    n = 500
    for seq in range(n):
        pub.put(zm.encode_beacon(zm.Beacon(time.time(), "A", seq, 0.01 * seq, 0.5, 0.0, 0.5)))
    deadline = time.monotonic() + 10
    while tap.samples < n and time.monotonic() < deadline:
        time.sleep(0.01)
    tap.stop()
    assert tap.samples == n
    assert [m["seq"] for t, m in log.msgs if t == "/robot/A/beacon"] == list(range(n))
    tr = rec.loss.zenoh["beacon/A"]
    assert (tr.received, tr.gaps, tr.repeats) == (n, 0, 0)


def test_zenoh_tap_logs_each_sample_at_its_receive_time_not_at_its_poll():
    """Batched with a 50 ms poll, each beacon's log time is still its receive time: within a few ms of
    its put, not up to the 50 ms the tap's thread sleeps between drains."""
    from comms import messages as zm
    from comms.session import ZenohConfig, free_port, open_session
    from tools.recorder import Recorder, ZenohTap

    class _Log:  # the recorder's log API, keeping the log times
        dropped = 0

        def __init__(self):
            self.times = {}

        def add_channel(self, *_a, **_k):
            return 0

        def write(self, topic, t_ns, message, publish_time_ns=None):
            if topic == "/robot/A/beacon":
                self.times[message["seq"]] = t_ns
            return True

        def metadata(self, *_a):
            pass

    log = _Log()
    rec = Recorder(log)
    ep = f"tcp/127.0.0.1:{free_port()}"
    rx = open_session(ZenohConfig(listen=[ep]))
    tx = open_session(ZenohConfig(connect=[ep]))
    tap = ZenohTap(rx, "fstamp", rec, poll_s=0.05)
    try:
        pub = tx.declare_publisher(zm.beacon_key("fstamp", "A"))
        _wait_matched(pub)
        put_ns = {}
        for seq in range(20):
            put_ns[seq] = time.time_ns()
            pub.put(zm.encode_beacon(zm.Beacon(time.time(), "A", seq, 0.0, 0.5, 0.0, 0.5)))
            time.sleep(0.013)        # not a multiple of the poll: the puts fall all over it
        deadline = time.monotonic() + 5
        while len(log.times) < 20 and time.monotonic() < deadline:
            time.sleep(0.01)
    finally:
        tap.stop()
        tx.close()
    delay_ms = sorted((log.times[s] - put_ns[s]) / 1e6 for s in put_ns)
    assert len(delay_ms) == 20 and delay_ms[0] >= 0.0 and delay_ms[-1] < 10.0, delay_ms


def _wait_matched(pub, timeout_s=20.0):
    """Wait until the recorder's subscription has reached this publisher."""
    deadline = time.monotonic() + timeout_s
    while not pub.matching_status.matching:
        assert time.monotonic() < deadline, "the recorder's Zenoh subscriber never matched"
        time.sleep(0.02)
    time.sleep(0.1)


def test_record_cli_over_zenoh_sigterm(tmp_path):
    import zenoh  # noqa: F401

    from comms import messages as zm
    from comms.session import ZenohConfig, free_port, open_session

    port = free_port()
    out = tmp_path / "cli.mcap"
    proc = subprocess.Popen([sys.executable, "-m", "tools.cli", "record", "--out", str(out), "--no-can",
                             "--zenoh-listen", f"tcp/127.0.0.1:{port}", "--fleet", "f1"],
                            stdout=subprocess.PIPE, stderr=subprocess.PIPE, text=True, cwd=ROOT)
    line = proc.stdout.readline()
    assert "recording" in line, proc.stderr.read() if proc.poll() is not None else line
    sess = open_session(ZenohConfig(connect=[f"tcp/127.0.0.1:{port}"]))
    try:
        pub = sess.declare_publisher(zm.beacon_key("f1", "A"))
        _wait_matched(pub)
        for seq in range(50):
            pub.put(zm.encode_beacon(zm.Beacon(time.time(), "A", seq, 0.01 * seq, 0.5, 0.0, 0.5)))
            time.sleep(0.005)
        time.sleep(0.5)
    finally:
        sess.close()
    proc.send_signal(signal.SIGTERM)
    stdout, stderr = proc.communicate(timeout=20)
    assert proc.returncode == 0, stderr
    assert "nothing lost" in stdout and "beacon gaps 0" in stdout
    summary, msgs, meta = _read_all(out)
    beacons = [m for t, _s, m in msgs if t == "/robot/A/beacon"]
    assert [b["seq"] for b in beacons] == list(range(50))
    assert meta["loss_summary"]["beacon_gaps_total"] == "0"
    assert any(t == "/viz/scene" for t, _s, _m in msgs)


def test_record_sigkill_then_recover(tmp_path):
    from comms import messages as zm
    from comms.session import ZenohConfig, free_port, open_session

    port = free_port()
    out, fixed = tmp_path / "killed.mcap", tmp_path / "fixed.mcap"
    proc = subprocess.Popen([sys.executable, "-m", "tools.cli", "record", "--out", str(out), "--no-can",
                             "--zenoh-listen", f"tcp/127.0.0.1:{port}", "--fleet", "f2"],
                            stdout=subprocess.PIPE, stderr=subprocess.PIPE, text=True, cwd=ROOT)
    assert "recording" in proc.stdout.readline()
    sess = open_session(ZenohConfig(connect=[f"tcp/127.0.0.1:{port}"]))
    try:
        pub = sess.declare_publisher(zm.beacon_key("f2", "A"))
        _wait_matched(pub)
        for seq in range(300):  # 3 s at 100 Hz: the 1 s flush interval closes chunks on the way
            pub.put(zm.encode_beacon(zm.Beacon(time.time(), "A", seq, 0.01 * seq, 0.5, 0.0, 0.5)))
            time.sleep(0.01)
        proc.send_signal(signal.SIGKILL)
        proc.wait(10)
    finally:
        sess.close()
        proc.stdout.close()
        proc.stderr.close()
    res = cmd_log.recover(str(out), str(fixed))
    assert not res.complete
    with open(fixed, "rb") as f:
        seqs = [json.loads(m.data)["seq"] for _s, c, m in make_reader(f).iter_messages() if c.topic == "/robot/A/beacon"]
    assert seqs == list(range(len(seqs)))  # a gap-free prefix
    assert len(seqs) >= 150  # at most ~1 s (the flush interval) plus the chunk in progress is lost


def test_can_tap_stop_logs_its_backlog(tmp_path) -> None:
    """A tap that fell behind (here: asleep for 0.5 s between polls, as a starved recorder is) still has
    frames in its socket when it is stopped. stop() logs every one of them (a tap that left at its next
    wake-up would lose the backlog while the loss summary said nothing was lost)."""
    from hal import codec
    from hal.bus import CanConfig, open_bus
    from hal.frames import ImuSample
    from tools.mcaplog import AsyncMcapLog
    from tools.recorder import CanTap, Recorder

    log = AsyncMcapLog(tmp_path / "drain.mcap")
    rec = Recorder(log, robots={1: "A"})
    chan = f"drain_{os.getpid()}"
    tx = open_bus(CanConfig(interface="virtual", channel=chan))
    tap = CanTap(open_bus(CanConfig(interface="virtual", channel=chan)), rec, poll_s=0.5)
    tap.start()
    time.sleep(0.1)                                   # the tap found the bus empty and sleeps
    frames = [codec.encode_imu(ImuSample(1, 0.001 * k, 0.0, 0.0, 9.81), k % 16) for k in range(200)]
    for f in frames:
        tx.send(f)
    tap.stop()
    assert not tap.is_alive()
    assert tap.frames == len(frames)
    summary = rec.finish()
    log.close()
    tx.close()
    assert summary["can_frames_total"] == len(frames) and summary["can_counter_gaps_total"] == 0, summary
    with open(tmp_path / "drain.mcap", "rb") as f:
        raw = [json.loads(m.data) for _s, _c, m in make_reader(f).iter_messages(topics=[f"/can/{chan}"])]
    assert [bytes(r["data"]) for r in raw] == [f.data for f in frames]


def test_recorder_goes_on_in_a_new_part_file_with_its_channels_and_metadata(tmp_path):
    """A recorder handed the next file (tools.recorder.output.open_recording) registers its channels there
    with the same schemas, and its loss accounting and fleet state carry on across the parts."""
    from comms import messages as zm
    from hal import codec
    from hal.frames import ImuSample
    from tools.recorder import Recorder, RecordingInfo, open_recording

    info = RecordingInfo("fleet0", {1: "A", 2: "B"}, "", "realtime")
    parts = [tmp_path / "part1.mcap", tmp_path / "part2.mcap"]
    first = open_recording(parts[0], info)
    rec = Recorder(first, robots={1: "A", 2: "B"}, offsets_m={"A": 0.0, "B": -1.0}, order=["A", "B"])
    t0 = 1_800_000_000.0

    def feed(k: int) -> None:
        t = t0 + 0.005 * k
        f = codec.encode(ImuSample(1, 0.01, 0.0, 0.1, 9.8), k % 16)
        f.timestamp_s, f.channel = t, "vcan0"
        rec.on_can_frame(f)
        rec.on_zenoh(zm.beacon_key("fleet0", "A"), zm.encode_beacon(zm.Beacon(t, "A", k, 0.1 * k, 0.5, 0.1 * k, 0.5)),
                     int(t * 1e9))
        for car, x in (("A", 0.1 * k), ("B", 0.1 * k - 1.0)):
            rec.on_plant_state(car, {"timestamp_s": t, "x_m": x, "pitch_rad": 0.0, "fallen": False}, int(t * 1e9))
        rec.tick(int(t * 1e9))

    for k in range(5):
        feed(k)
    rec.log = open_recording(parts[1], info)
    first.close()
    for k in range(5, 20):  # counters 5..15, then 0..3: no gap across the parts
        feed(k)
    s = rec.finish()
    rec.log.close()
    assert s["lost_total"] == 0 and s["can_frames_total"] == 20 and s["zenoh_received_total"] == 20
    seen = []
    # the first beacon's mode is an /events entry; the second part has none: the fleet state carried over
    for path, n, events in zip(parts, (5, 15), ({"/events": 1}, {})):
        with open(path, "rb") as f:
            reader = make_reader(f)
            summary = reader.get_summary()
            counts = {summary.channels[c].topic: k for c, k in summary.statistics.channel_message_counts.items()}
            seen.append({ch.topic: (summary.schemas[ch.schema_id].name, summary.schemas[ch.schema_id].data)
                         for ch in summary.channels.values()})
            meta = {m.name: m.metadata for m in reader.iter_metadata()}
        assert counts == {"/can/vcan0": n, "/robot/A/imu": n, "/robot/A/beacon": n, "/plant/A/state": n,
                          "/plant/B/state": n, "/viz/scene": n, "/tf": n, "/formation/gaps": n, **events}, path
        assert meta["recording"]["fleet"] == "fleet0" and meta["recording"]["mode"] == "realtime"
    assert {t: v for t, v in seen[0].items() if t != "/events"} == seen[1]  # /formation/gaps: its ids' schema
    assert "loss_summary" in meta  # written once, at the end, into the file then open
