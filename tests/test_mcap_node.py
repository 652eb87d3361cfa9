"""An independent reader: @mcap/core's McapIndexedReader (the one Foxglove uses) reads our MCAP files.

Runs ``node tests/js/read_mcap.mjs``; needs node and ``tests/js/node_modules`` (installed by
``tests/js/setup.sh`` outside the test session, which has no network). Skips when either is missing.
"""
from __future__ import annotations

import json
import math
import pathlib
import subprocess

import pytest
from mcap.reader import make_reader

from tests.node_helpers import need_node
from tools import cmd_log, schemas
from tools import foxglove as fx
from tools.mcaplog import AsyncMcapLog, McapLog

ROOT = pathlib.Path(__file__).resolve().parent.parent
JS = ROOT / "tests" / "js"

pytestmark = pytest.mark.node


def _need_node() -> str:
    return need_node("@mcap/core", "@mcap/support", "@foxglove/schemas", "ajv")


def _node_read(path: pathlib.Path, *extra: str) -> tuple[int, dict, str]:
    proc = subprocess.run([_need_node(), str(JS / "read_mcap.mjs"), str(path), *extra], capture_output=True,
                          text=True, timeout=120)
    out = json.loads(proc.stdout) if proc.stdout.strip() else {}
    return proc.returncode, out, proc.stderr


def _python_counts(path: pathlib.Path) -> dict[str, int]:
    counts: dict[str, int] = {}
    with open(path, "rb") as f:
        for _s, ch, _m in make_reader(f).iter_messages():
            counts[ch.topic] = counts.get(ch.topic, 0) + 1
    return counts


def _write_every_channel(log, seconds: float = 2.0) -> None:
    cars = ["A", "B", "C"]
    dt = 0.005
    for k in range(int(seconds / dt)):
        t_ns = 1_765_000_000_000_000_000 + int(k * dt * 1e9)
        ts = t_ns / 1e9
        state = []
        for i, c in enumerate(cars):
            x = -1.0 * i + 0.3 * k * dt
            pitch = 0.05 * math.sin(k * dt * 3 + i)
            log.write(f"/plant/{c}/state", t_ns, {"timestamp_s": ts, "x_m": x, "v_m_s": 0.3, "pitch_rad": pitch,
                                                   "pitch_rate_rad_s": 0.0, "yaw_rad": 0.0, "yaw_rate_rad_s": 0.0,
                                                   "torque_left_nm": 0.1, "torque_right_nm": 0.1,
                                                   "fallen": False})
            log.write(f"/robot/{c}/telemetry", t_ns, {"timestamp_s": ts, "mode": "formation", "est_x_m": x,
                                                       "missing_neighbours": [], "torque_left_nm": float("nan")})
            log.write(f"/robot/{c}/imu", t_ns, {"timestamp_s": ts, "arbitration_id": (i + 1) << 5 | 2,
                                                 "message": "Imu", "gyro_pitch_rad_s": 0.01, "counter": k % 16})
            d = bytes([k % 256, 1, 2, 3, 4, 5, 6, 7])
            log.write("/can/vcan0", t_ns, {"timestamp_s": ts, "channel": "vcan0", "arbitration_id": (i + 1) << 5 | 2,
                                           "is_extended_id": False, "is_error_frame": False, "is_remote_frame": False,
                                           "dlc": 8, "data_hex": d.hex(), "data": list(d)})
            if k % 4 == 0:
                log.write(f"/robot/{c}/beacon", t_ns, {"timestamp_s": ts, "sender": c, "seq": k // 4, "x_m": x})
            state.append({"id": c, "x_m": x, "pitch_rad": pitch, "yaw_rad": 0.0, "slot_x_m": -1.0 * i, "fallen": False})
        if k % 10 == 0:
            log.write("/viz/scene", t_ns, fx.scene_update(t_ns, state))
            log.write("/tf", t_ns, fx.frame_transforms(t_ns, state))
            log.write("/reference", t_ns, {"timestamp_s": ts, "x_m": 0.3 * k * dt, "v_m_s": 0.3, "seq": k})
            log.write("/formation/gaps", t_ns, {"timestamp_s": ts, "gap_A_B_m": 1.0, "gap_B_C_m": 1.0})
        if k % 100 == 0:
            log.write("/events", t_ns, fx.log_event(t_ns, fx.INFO, f"step {k}", "test"))
            log.write("/can/decode_errors", t_ns, {"timestamp_s": ts, "arbitration_id": 0x7ff, "reason": "unknown_id",
                                                   "errors_total": k // 100 + 1})
    log.metadata("loss_summary", {"can_gaps": 0, "beacon_gaps": 0})


@pytest.mark.parametrize("cls", [McapLog, AsyncMcapLog])
def test_node_indexed_reader_reads_everything(tmp_path, cls):
    _need_node()
    path = tmp_path / "all.mcap"
    with cls(path, chunk_size=128 * 1024) as log:
        _write_every_channel(log)
    rc, out, err = _node_read(path, "--vendored", str(ROOT / "tools" / "foxglove_schemas"))
    assert rc == 0, err
    assert out["problems"] == []
    py = _python_counts(path)
    assert {t: c["messages"] for t, c in out["channels"].items()} == py
    assert out["messages"] == sum(py.values()) > 5_000
    assert all(c["schema"] for c in out["channels"].values())
    assert set(out["validated"]) == {"foxglove.SceneUpdate", "foxglove.FrameTransforms", "foxglove.Log"}


def test_node_reads_recovered_file(tmp_path):
    _need_node()
    full, cut, fixed = tmp_path / "full.mcap", tmp_path / "cut.mcap", tmp_path / "fixed.mcap"
    with McapLog(full, chunk_size=32 * 1024) as log:
        _write_every_channel(log, seconds=1.0)
    data = full.read_bytes()
    cut.write_bytes(data[: len(data) * 2 // 3])
    cmd_log.recover(str(cut), str(fixed))
    rc, out, err = _node_read(fixed)
    assert rc == 0, err
    assert {t: c["messages"] for t, c in out["channels"].items()} == _python_counts(fixed)


def test_node_catches_invalid_foxglove_message(tmp_path):
    _need_node()
    path = tmp_path / "bad.mcap"
    with McapLog(path) as log:
        log.add_channel("/viz/scene", *schemas.scene_update())
        bad = fx.scene_update(0, [{"id": "A", "x_m": 0.0, "pitch_rad": 0.0}])
        del bad["entities"][0]["cubes"][0]["size"]
        log.write("/viz/scene", 0, bad)
    rc, out, err = _node_read(path)
    assert rc == 1 and "foxglove.SceneUpdate invalid" in err


def test_node_reads_a_recorder_log(tmp_path):
    """A file written by the real recorder path (tools.recorder.Recorder) with the SITL mix of bench_recorder."""
    import importlib.util

    from tools.recorder import Recorder

    _need_node()
    spec = importlib.util.spec_from_file_location("bench_recorder", ROOT / "bench" / "bench_recorder.py")
    bench = importlib.util.module_from_spec(spec)
    spec.loader.exec_module(bench)
    path = tmp_path / "rec.mcap"
    log = AsyncMcapLog(path)
    rec = Recorder(log, robots={1: "A", 2: "B", 3: "C"}, offsets_m={"A": 0.0, "B": -1.0, "C": -2.0},
                   order=["A", "B", "C"])
    t0 = 1_765_000_000.0
    for k in range(400):  # 2 s of 3-car SITL traffic
        bench._feed(rec, bench._tick(k, t0), int((t0 + k / 200) * 1e9))
    s = rec.finish()
    log.close()
    assert s["lost_total"] == 0 and s["can_decode_errors_total"] == 0
    rc, out, err = _node_read(path)
    assert rc == 0, err
    assert {t: c["messages"] for t, c in out["channels"].items()} == _python_counts(path)
    assert {"/viz/scene", "/tf", "/robot/A/imu", "/robot/C/heartbeat", "/can/vcan0", "/plant/B/state",
            "/robot/B/telemetry", "/robot/A/beacon", "/formation/gaps"} <= set(out["channels"])
    assert {"foxglove.SceneUpdate", "foxglove.FrameTransforms", "foxglove.Log"} <= set(out["validated"])
