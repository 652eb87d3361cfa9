"""Recorder throughput and CPU share with the message mix of a 3-car SITL run.

Mix per car and second (what the recorder sees in SITL): 200 Hz telemetry
(Zenoh), 200 Hz plant state, 50 Hz beacons, ~840 CAN frames (Imu, Encoders,
MotorCommand, MotorStatus at 200 Hz, four heartbeats at 10 Hz), each logged
raw and DBC-decoded; plus the recorder's own 20 Hz scene, tf and gaps.

Figures (all measured in this run):

- ``recorder sustained``: messages/s through the whole recorder path
  (:class:`tools.recorder.Recorder`: CAN decode + E2E check, Zenoh decode,
  JSON encode, :class:`tools.mcaplog.AsyncMcapLog` queue and writer thread,
  zstd chunks) until the file is closed, fed as fast as possible;
  baseline: a bare ``mcap.writer.Writer`` writing the same pre-encoded
  messages (what MCAP itself costs in Python).
- ``recorder CPU at 3-car SITL load``: process CPU time / wall time while the
  same mix is fed paced in real time, one 5 ms batch per control step (as the
  taps hand over what their 5 ms polls found); includes the pacing loop itself.

What this leaves out: receiving. The taps' own cost (python-can's
``udp_multicast`` receive of each frame, Zenoh's threads, the wake-ups) comes on
top in the real process, about as much again. The issue 5 target (< 25 % of a
core) is for the whole ``dualbeacon record`` process in a real-time 3-car SITL:
``bench_sitl``'s ``RT SITL CPU record`` row (docs/benchmarks.md, "Recorder").
"""
from __future__ import annotations

import os
import tempfile
import time

from mcap.reader import make_reader
from mcap.writer import CompressionType, Writer

from comms import messages as zm
from hal import codec
from hal.frames import DriverState, EncoderSample, Heartbeat, ImuSample, MotorCommand, MotorStatus, NodeRole
from tools.bench import Figure
from tools.mcaplog import AsyncMcapLog
from tools.recorder import Recorder

CARS = ("A", "B", "C")
CONTROL_HZ = 200
SITL_SECONDS = 10.0   # data fed in the sustained test
PACED_SECONDS = 4.0   # real-time run for the CPU share


def _tick(k: int, t0: float) -> list[tuple]:
    """Everything the recorder receives in control step ``k`` (5 ms)."""
    t = t0 + k / CONTROL_HZ
    out: list[tuple] = []
    for i, car in enumerate(CARS):
        node = i + 1
        c = k % 16
        x = -1.0 * i + 0.5 * k / CONTROL_HZ
        for f in (codec.encode(ImuSample(node, 0.01, 0.0, 0.1, 9.8), c),
                  codec.encode(EncoderSample(node, 10 * k, 10 * k), c),
                  codec.encode(MotorCommand(node, 0.2, 0.2, True), c),
                  codec.encode(MotorStatus(node, DriverState.ARMED, torque_left_measured_nm=0.2,
                                           torque_right_measured_nm=0.2, bus_voltage_v=12.0))):
            f.timestamp_s, f.channel = t, "vcan0"
            out.append(("can", f))
        if k % 20 == i:  # 10 Hz heartbeats, 4 roles
            for role in NodeRole:
                f = codec.encode(Heartbeat(node, role, 1, k * 5))
                f.timestamp_s, f.channel = t, "vcan0"
                out.append(("can", f))
        out.append(("zen", zm.telemetry_key("fleet0", car), zm.encode_telemetry(zm.Telemetry(
            t, car, k, zm.SafetyMode.BALANCING, (), {"obs_x_m": x, "obs_v_m_s": 0.5, "desired_x_m": x,
                                                      "desired_v_m_s": 0.5, "desired_pitch_rad": 0.0,
                                                      "desired_pitch_rate_rad_s": 0.0, "est_x_m": x,
                                                      "est_v_m_s": 0.5, "est_pitch_rad": 0.01,
                                                      "torque_left_nm": 0.2, "torque_right_nm": 0.2,
                                                      "loop_period_s": 0.005, "compute_s": 1e-4}))))
        out.append(("plant", car, {"timestamp_s": t, "x_m": x, "v_m_s": 0.5, "pitch_rad": 0.01,
                                   "pitch_rate_rad_s": 0.0, "yaw_rad": 0.0, "yaw_rate_rad_s": 0.0,
                                   "torque_left_nm": 0.2, "torque_right_nm": 0.2, "fallen": False}))
        if k % 4 == 0:
            out.append(("zen", zm.beacon_key("fleet0", car), zm.encode_beacon(zm.Beacon(
                t, car, k // 4, x, 0.5, x, 0.5))))
    if k % 10 == 0:
        out.append(("tick",))
    return out


def _feed(rec: Recorder, items: list[tuple], t_ns: int) -> None:
    for it in items:
        kind = it[0]
        if kind == "can":
            rec.on_can_frame(it[1], t_ns)
        elif kind == "zen":
            rec.on_zenoh(it[1], it[2], t_ns)
        elif kind == "plant":
            rec.on_plant_state(it[1], it[2], t_ns)
        else:
            rec.tick(t_ns)


def _new_recorder(path: str) -> tuple[AsyncMcapLog, Recorder]:
    log = AsyncMcapLog(path, max_queue=1_000_000)
    return log, Recorder(log, robots={1: "A", 2: "B", 3: "C"}, offsets_m={"A": 0.0, "B": -1.0, "C": -2.0},
                         order=list(CARS))


def _sustained(tmp: str) -> tuple[float, int, str, int]:
    t0 = 1_765_000_000.0
    ticks = [_tick(k, t0) for k in range(int(SITL_SECONDS * CONTROL_HZ))]
    path = os.path.join(tmp, "rec.mcap")
    log, rec = _new_recorder(path)
    start = time.perf_counter()
    for k, items in enumerate(ticks):
        _feed(rec, items, int((t0 + k / CONTROL_HZ) * 1e9))
    rec.finish()
    log.close()
    wall = time.perf_counter() - start
    return log.message_count / wall, log.message_count, path, log.dropped


def _bare(src: str, tmp: str) -> float:
    with open(src, "rb") as f:
        r = make_reader(f)
        summary = r.get_summary()
        msgs = [(m.channel_id, m.log_time, m.data) for _s, _c, m in r.iter_messages(log_time_order=False)]
    path = os.path.join(tmp, "bare.mcap")
    start = time.perf_counter()
    with open(path, "wb") as out:
        w = Writer(out, chunk_size=512 * 1024, compression=CompressionType.ZSTD)
        w.start()
        ids = {}
        for cid, ch in summary.channels.items():
            sc = summary.schemas[ch.schema_id]
            sid = w.register_schema(sc.name, sc.encoding, sc.data)
            ids[cid] = w.register_channel(ch.topic, ch.message_encoding, sid)
        for cid, t, data in msgs:
            w.add_message(ids[cid], t, data, t)
        w.finish()
    return len(msgs) / (time.perf_counter() - start)


def _paced(tmp: str) -> tuple[float, float, int]:
    n = int(PACED_SECONDS * CONTROL_HZ)
    t0 = time.time()
    ticks = [_tick(k, t0) for k in range(n)]
    log, rec = _new_recorder(os.path.join(tmp, "paced.mcap"))
    period = 1.0 / CONTROL_HZ
    wall0, cpu0 = time.perf_counter(), time.process_time()
    for k, items in enumerate(ticks):
        _feed(rec, items, time.time_ns())
        delay = wall0 + (k + 1) * period - time.perf_counter()
        if delay > 0:
            time.sleep(delay)
    rec.finish()
    log.close()
    wall, cpu = time.perf_counter() - wall0, time.process_time() - cpu0
    return cpu / wall, log.message_count / wall, log.dropped


def run() -> list[Figure]:
    with tempfile.TemporaryDirectory() as tmp:
        rate, n, path, dropped = _sustained(tmp)
        bare = _bare(path, tmp)
        share, load_rate, dropped_paced = _paced(tmp)
    return [
        Figure(f"recorder sustained, 3-car SITL mix ({n} msgs, {dropped} dropped)", rate, "msg/s",
               "bare mcap Writer, same pre-encoded msgs", bare, ">= 20000", rate >= 20_000 and dropped == 0),
        Figure(f"recorder CPU at 3-car SITL load, Recorder + log only, no receive ({load_rate:.0f} msg/s, "
               f"{dropped_paced} dropped)", 100 * share, "% of one core", "", None, "< 25",
               share < 0.25 and dropped_paced == 0),
    ]


if __name__ == "__main__":
    from tools.bench import print_table

    print_table(run())
