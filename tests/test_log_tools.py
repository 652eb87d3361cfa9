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
from tools.errors import LogError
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


@pytest.mark.parametrize("ext", [".log", ".asc", ".blf"])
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
        cmd_log.export_can(str(src), str(tmp_path / "x.csv"))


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
        assert cli_main(["replay", str(src), "--bus", "virtual:replay_test", "--speed", "10"]) == 0
        th.join(20)
    finally:
        rx.close()
    assert [(f.arbitration_id, bytes(f.data)) for _t, f in got] == [(f["arbitration_id"], bytes(f["data"]))
                                                                   for f in frames]
    # timing: every frame within 3 ms of its scheduled (log time / 10) offset from the first
    # (the virtual bus stamps each frame when it is sent)
    start = got[0][1].timestamp_s
    for (_t, g), f in zip(got, frames):
        assert (g.timestamp_s - start) == pytest.approx((f["timestamp_s"] - t0) / 10, abs=3e-3)


def test_replay_resim_hook_and_errors(tmp_path, capsys):
    from tools import replay

    with pytest.raises(NotImplementedError, match="resim"):
        replay.resim("x.mcap")
    src = tmp_path / "r.mcap"
    _can_log(src, 3)
    assert cli_main(["replay", str(src), "--resim"]) == 2
    assert "not implemented" in capsys.readouterr().err
    assert cli_main(["replay", str(tmp_path / "missing.mcap"), "--bus", "virtual:x"]) == 1
    assert "no such file" in capsys.readouterr().err
    with McapLog(tmp_path / "nocan.mcap") as log:
        log.write("/plant/A/state", 1, _state(1))
    assert cli_main(["replay", str(tmp_path / "nocan.mcap"), "--bus", "virtual:x"]) == 1
    assert "no raw CAN frames" in capsys.readouterr().err
