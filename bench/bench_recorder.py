"""Recorder throughput and CPU share with the message mix of a 3-car SITL run.

Mix per car and second (what the recorder sees in SITL): 200 Hz telemetry
(Zenoh), 200 Hz plant state, 50 Hz beacons, ~840 CAN frames (Imu, Encoders,
MotorCommand, MotorStatus at 200 Hz, four heartbeats at 10 Hz), each logged
raw and DBC-decoded; plus the recorder's own 20 Hz scene, tf and gaps.

Figures (each beside a baseline from the same run):

- ``recorder sustained``: messages/s through the whole recorder path
  (:class:`tools.recorder.Recorder`: CAN decode + E2E check, Zenoh decode,
  JSON encode, :class:`tools.mcaplog.AsyncMcapLog` queue and writer thread,
  mcap's public ``Writer``, zstd chunks) until the file is closed, fed as
  fast as possible; baseline: a bare ``mcap.writer.Writer`` writing the same
  pre-encoded messages (what MCAP itself costs in Python). Target >= 20 000.
- ``recorder CPU at 3-car SITL load``: process CPU time / wall time while the
  same mix is fed paced in real time, one 5 ms batch per control step (as the
  taps hand over what their polls found); includes the pacing loop itself.
  Target < 25 % of one core.
- ``CAN receive + recorder``: the CAN part of the mix sent by another
  process over ``udp_multicast`` (in a private network namespace; skipped
  without root), received by :class:`tools.recorder.CanTap` (batched drain
  of the HAL bus) into a Recorder; process CPU / wall. Baseline: python-can's
  ``Notifier`` with a ``Listener`` feeding the same Recorder (a wake-up and
  python-can's receive path per frame). CanTap must log every frame sent,
  each at its kernel receive time; the Notifier's count is shown beside it
  (its ``stop`` does not drain what a thread that fell behind left queued).

What this leaves out: Zenoh's receive (its threads and wake-ups). The target
for the whole ``dualbeacon record`` process in a real-time 3-car SITL (< 25 %
of a core) is ``bench_sitl``'s ``RT SITL CPU record`` row.
"""
from __future__ import annotations

import json
import os
import statistics
import tempfile
import time

from mcap.reader import make_reader
from mcap.writer import CompressionType, Writer

from comms import messages as zm
from hal import codec
from hal.frames import DriverState, EncoderSample, Heartbeat, ImuSample, MotorCommand, MotorStatus, NodeRole
from tools.bench import Figure
from tools.mcaplog import AsyncMcapLog
from tools.recorder import CanTap, Recorder

CARS = ("A", "B", "C")
CONTROL_HZ = 200
SITL_SECONDS = 10.0   # data fed in the sustained test
PACED_SECONDS = 4.0   # real-time run for the CPU share
RECEIVE_SECONDS = 4.0  # CAN sent over udp_multicast for the receive comparison, per run
RECEIVE_CHANNEL = "239.74.163.2"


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


def _can_mix(k: int) -> list[list]:
    """The CAN frames of control step ``k`` in the order of a SITL period: the plant's sensor frames of
    the three cars at its start, each firmware's command (and the plant's motor status) 1 ms apart."""
    c = k % 16
    sensors = [codec.encode(m, c) for node in (1, 2, 3)
               for m in (ImuSample(node, 0.01, 0.0, 0.1, 9.8), EncoderSample(node, 10 * k, 10 * k))]
    out = [sensors]
    for node in (1, 2, 3):
        burst = [codec.encode(MotorCommand(node, 0.2, 0.2, True), c),
                 codec.encode(MotorStatus(node, DriverState.ARMED, torque_left_measured_nm=0.2,
                                          torque_right_measured_nm=0.2, bus_voltage_v=12.0))]
        if k % 20 == node:
            burst += [codec.encode(Heartbeat(node, role, 1, k * 5)) for role in NodeRole]
        out.append(burst)
    return out


def _send_can(port: int, python_can: bool, conn) -> None:
    """Another process: send RECEIVE_SECONDS of the CAN mix, paced, through the HAL or bare python-can."""
    import can

    from hal.bus import CanConfig, open_bus

    if python_can:
        bus = can.Bus(interface="udp_multicast", channel=RECEIVE_CHANNEL, port=port, receive_own_messages=False)
        send = lambda f: bus.send(can.Message(arbitration_id=f.arbitration_id, data=f.data,  # noqa: E731
                                              is_extended_id=False))
    else:
        hal = open_bus(CanConfig("udp_multicast", RECEIVE_CHANNEL, options={"port": port}))
        send, bus = hal.send, hal
    n = sent = 0
    conn.send("ready")
    conn.recv()
    t0 = time.monotonic()
    for k in range(int(RECEIVE_SECONDS * CONTROL_HZ)):
        for j, burst in enumerate(_can_mix(k)):
            delay = t0 + k / CONTROL_HZ + 0.001 * j - time.monotonic()
            if delay > 0:
                time.sleep(delay)
            for f in burst:
                send(f)
                sent += 1
        n += 1
    conn.send(sent)
    time.sleep(0.2)
    bus.shutdown() if python_can else bus.close()


def _grow_receive_buffer(fd: int) -> None:
    """Give a socket (by its descriptor) the receive buffer the HAL asks for its own."""
    import socket

    from hal.backends.rcvbuf import RCVBUF_BYTES

    sock = socket.socket(fileno=os.dup(fd))
    try:
        sock.setsockopt(socket.SOL_SOCKET, getattr(socket, "SO_RCVBUFFORCE", 33), RCVBUF_BYTES)
    finally:
        sock.close()


def _receive_run(tmp: str, port: int, notifier: bool) -> tuple[float, int, int, bool]:
    """(process CPU / wall, frames logged, frames sent, all with kernel timestamps) of one receive run."""
    import multiprocessing as mp

    import can

    from hal.bus import CanConfig, open_bus
    from hal.frames import Frame

    log, rec = _new_recorder(os.path.join(tmp, f"recv{port}.mcap"))
    if notifier:
        class RecorderListener(can.Listener):  # python-can's way: one call per message, on its thread
            def on_message_received(self, msg: can.Message) -> None:
                rec.on_can_frame(Frame(msg.arbitration_id, bytes(msg.data), msg.timestamp, msg.is_extended_id,
                                       msg.is_error_frame, msg.is_remote_frame, msg.dlc, RECEIVE_CHANNEL))

        bus = can.Bus(interface="udp_multicast", channel=RECEIVE_CHANNEL, port=port, receive_own_messages=False)
        _grow_receive_buffer(bus.fileno())  # as the HAL does for its own socket: the same buffer either way
        rx = can.Notifier(bus, [RecorderListener()], timeout=0.1)
    else:
        tap = CanTap(open_bus(CanConfig("udp_multicast", RECEIVE_CHANNEL, options={"port": port})), rec)
        tap.start()
    here, there = mp.get_context("fork").Pipe()
    sender = mp.get_context("fork").Process(target=_send_can, args=(port, notifier, there), daemon=True)
    sender.start()
    try:
        if not here.poll(30) or here.recv() != "ready":
            raise RuntimeError("the CAN sender did not start")
        wall0, cpu0 = time.perf_counter(), time.process_time()
        here.send("go")
        if not here.poll(RECEIVE_SECONDS + 30):
            raise RuntimeError("the CAN sender did not finish")
        sent = here.recv()
        time.sleep(0.1)  # the last frames in flight
        wall, cpu = time.perf_counter() - wall0, time.process_time() - cpu0
    finally:
        sender.join(5)
        if sender.is_alive():
            sender.kill()
        if notifier:
            rx.stop()
            bus.shutdown()
        else:
            tap.stop()
    rec.finish()
    log.close()
    got = sum(rec.loss.can_frames.values())
    with open(log.path, "rb") as f:  # each raw frame logged at the interface's (epoch) receive time
        raw = [(m.log_time, json.loads(m.data)["timestamp_s"]) for _s, c, m in make_reader(f).iter_messages()
               if c.topic == f"/can/{RECEIVE_CHANNEL}"]
    kernel = len(raw) == got and all(ts > 1e9 and lt == int(ts * 1e9) for lt, ts in raw)
    return cpu / wall, got, sent, kernel


def _can_receive(tmp: str) -> list[Figure]:
    try:
        from hal import netns

        netns.enter_private_netns()
    except Exception as exc:  # noqa: BLE001 - any failure means: skip, and say why
        return [Figure(f"CAN receive + recorder skipped: no private network namespace ({exc})", float("nan"), "-")]
    tap, lib = [], []
    try:
        for i in range(2):  # interleaved
            tap.append(_receive_run(tmp, 44100 + 2 * i, notifier=False))
            lib.append(_receive_run(tmp, 44101 + 2 * i, notifier=True))
    except Exception as exc:  # noqa: BLE001 - report it and go on with the other figures
        return [Figure(f"CAN receive + recorder failed: {str(exc)[:200]}", float("nan"), "-")]
    def received(runs: list[tuple[float, int, int, bool]]) -> str:
        return "/".join(f"{got}" for _, got, _, _ in runs) + ("" if all(k for *_, k in runs) else ", NO kernel stamps")

    sent = tap[0][2]
    tap_ok = all(got == n and kernel for _, got, n, kernel in tap)
    return [Figure(f"CAN receive + recorder, 3-car SITL frame mix over udp_multicast, {sent} frames a run "
                   f"(received: CanTap {received(tap)}, Notifier {received(lib)}; median of 2)",
                   100 * statistics.median(c for c, *_ in tap), "% of one core",
                   "python-can Notifier + Listener into the same Recorder", 100 * statistics.median(c for c, *_ in lib),
                   "every frame, kernel stamps", tap_ok)]


def run() -> list[Figure]:
    with tempfile.TemporaryDirectory() as tmp:
        rate, n, path, dropped = _sustained(tmp)
        bare = _bare(path, tmp)
        share, load_rate, dropped_paced = _paced(tmp)
        receive = _can_receive(tmp)
    return [
        Figure(f"recorder sustained, 3-car SITL mix ({n} msgs, {dropped} dropped)", rate, "msg/s",
               "bare mcap Writer, same pre-encoded msgs", bare, ">= 20000", rate >= 20_000 and dropped == 0),
        Figure(f"recorder CPU at 3-car SITL load, Recorder + log only, no receive ({load_rate:.0f} msg/s, "
               f"{dropped_paced} dropped)", 100 * share, "% of one core", "", None, "< 25",
               share < 0.25 and dropped_paced == 0),
        *receive,
    ]


if __name__ == "__main__":
    from tools.bench import print_table

    print_table(run())
