"""HAL cost: send + receive through the HAL against a bare python-can loop, on the same ``virtual`` bus.

HAL path, per frame: ``codec.encode_imu`` -> ``CanBus.send`` -> ``CanBus.recv``
-> ``E2EReceiver.accept`` (CRC, counter, decode to ``ImuSample``).
Bare path, per frame: ``can.Message(...)`` -> ``bus.send`` -> ``bus.recv`` on
python-can buses of the same channel, with a precomputed payload.

Both run alternately in short blocks in the same process; the headline figure
is the best block of each (least disturbed by other processes), the median is
shown too. Note that python-can's virtual bus deep-copies each sent message,
and a ``bytearray`` payload (what ``can.Message(data=...)`` stores) costs far
more to deep-copy than the immutable ``bytes`` the HAL hands over; the
"reused Message with bytes data" baseline removes that difference, so it is
the fairest measure of what the HAL itself adds.

The udp_multicast ping-pong (two processes bouncing one frame, the case of every SITL step) compares
three paths: the HAL's backend, which reads and writes python-can's socket itself through its public
``fileno()`` (:mod:`hal.backends.groupsocket`); the HAL over python-can's public ``send``/``recv``
alone (:class:`hal.backends.passthrough.PassThroughBus`: one group, filters in Python), which is
what dropping that workaround would cost; and bare python-can.

Only hal's adapter and backend modules import ``can`` in the project: this bench is the one other
place, because the bare loops are its baselines.
"""
from __future__ import annotations

import functools
import os
import statistics
import sys
import time
from pathlib import Path

sys.path.insert(0, str(Path(__file__).resolve().parent.parent))

import can  # noqa: E402  (the baseline)

from hal import codec  # noqa: E402
from hal.bus import CanConfig, open_bus  # noqa: E402
from hal.frames import Frame, ImuSample  # noqa: E402
from tools.bench import Figure  # noqa: E402

BLOCK = 2_000
BLOCKS = 30


def _hal_round(tx, rx, n: int) -> float:
    e2e = codec.E2EReceiver()
    sample = ImuSample(1, 0.1, -0.2, 0.3, 9.81)
    encode, send, recv, accept = codec.encode_imu, tx.send, rx.recv, e2e.accept
    t0 = time.perf_counter()
    for i in range(n):
        send(encode(sample, i))
        msg = accept(recv(1.0))  # type: ignore[arg-type]
    dt = time.perf_counter() - t0
    assert msg is not None and e2e.accepted == n, e2e.counts
    return dt / n


def _bare_round(tx: can.BusABC, rx: can.BusABC, n: int, data: bytes) -> float:
    send, recv, Message = tx.send, rx.recv, can.Message
    t0 = time.perf_counter()
    for _ in range(n):
        send(Message(arbitration_id=0x22, data=data, is_extended_id=False))
        msg = recv(1.0)
    dt = time.perf_counter() - t0
    assert msg is not None
    return dt / n


def _bare_tuned_round(tx: can.BusABC, rx: can.BusABC, n: int, data: bytes) -> float:
    """The tightest bare loop: one reused Message whose data is immutable ``bytes`` (as the HAL sends).

    python-can's virtual bus deep-copies every sent message; a ``bytearray`` payload (what
    ``can.Message(data=...)`` stores) is far slower to deep-copy than ``bytes``.
    """
    msg = can.Message(arbitration_id=0x22, is_extended_id=False)
    send, recv = tx.send, rx.recv
    t0 = time.perf_counter()
    for _ in range(n):
        msg.data = data
        msg.dlc = 8
        send(msg)
        got = recv(1.0)
    dt = time.perf_counter() - t0
    assert got is not None
    return dt / n


def _codec_costs(n: int = 50_000) -> tuple[float, float]:
    sample = ImuSample(1, 0.1, -0.2, 0.3, 9.81)
    frame = codec.encode_imu(sample, 0)
    t0 = time.perf_counter()
    for i in range(n):
        codec.encode_imu(sample, i)
    enc = (time.perf_counter() - t0) / n
    t0 = time.perf_counter()
    for _ in range(n):
        codec.decode(frame)
    dec = (time.perf_counter() - t0) / n
    return enc, dec


def _cantools_costs(n: int = 20_000) -> tuple[float, float]:
    msg = codec.DB.get_message_by_name("Imu")
    values = {"crc": 0, "counter": 1, "gyro_pitch_rad_s": 0.1, "gyro_yaw_rad_s": -0.2,
              "accel_x_m_s2": 0.3, "accel_z_m_s2": 9.81}
    data = msg.encode(values)
    t0 = time.perf_counter()
    for _ in range(n):
        msg.encode(values, strict=False)
    enc = (time.perf_counter() - t0) / n
    t0 = time.perf_counter()
    for _ in range(n):
        msg.decode(data, decode_choices=False)
    dec = (time.perf_counter() - t0) / n
    return enc, dec


PINGPONG = 3_000


def _pingpong_side(open_pair, first: bool, n: int, conn) -> None:
    """One side of a ping-pong; sends (CPU s of this thread, wall s) of its n round trips to ``conn``."""
    send, recv, close = open_pair()
    conn.send("ready")
    conn.recv()                     # both sides have joined their groups
    if first:
        send()
    c0, t0 = time.thread_time(), time.perf_counter()
    for i in range(n):
        assert recv() is not None, "lost a ping-pong frame"
        if first and i == n - 1:
            break
        send()
    conn.send((time.thread_time() - c0, time.perf_counter() - t0))
    close()


def _hal_pair(cfg: CanConfig, rx_id: int, tx_id: int):
    bus = open_bus(cfg)
    bus.set_filters([(rx_id, 0x7FF)])
    frame = Frame(tx_id, bytes(8))
    return (lambda: bus.send(frame)), (lambda: bus.recv(1.0)), bus.close


def _public_pair(cfg: CanConfig, rx_id: int, tx_id: int):
    """The HAL over python-can's public udp_multicast API only (no own socket I/O, filters in recv)."""
    from hal.backends.passthrough import PassThroughBus

    bus = PassThroughBus(cfg, cfg.channel or "")
    bus.set_filters([(rx_id, 0x7FF)])
    frame = Frame(tx_id, bytes(8))
    return (lambda: bus.send(frame)), (lambda: bus.recv(1.0)), bus.close


def _bare_pair(cfg: CanConfig, rx_id: int, tx_id: int):
    bus = can.Bus(interface="udp_multicast", channel=cfg.channel, receive_own_messages=False, **cfg.options)
    bus.set_filters([{"can_id": rx_id, "can_mask": 0x7FF, "extended": False}])
    msg = can.Message(arbitration_id=tx_id, data=bytes(8), is_extended_id=False)
    return (lambda: bus.send(msg)), (lambda: bus.recv(1.0)), bus.shutdown


def _pingpong(make, port: int) -> tuple[float, float]:
    """(CPU us per round trip and side, wall us per round trip) of two processes bouncing one frame."""
    import multiprocessing as mp

    cfg = CanConfig("udp_multicast", "239.74.163.2", options={"port": port})
    ctx = mp.get_context("fork")
    ends = [ctx.Pipe() for _ in range(2)]
    procs = [ctx.Process(target=_pingpong_side, args=(functools.partial(make, cfg, rx, tx), first, PINGPONG, c),
                         daemon=True)
             for (_, c), (rx, tx, first) in zip(ends, ((0x21, 0x22, True), (0x22, 0x21, False)))]
    for p in procs:
        p.start()
    try:
        for here, _ in ends:
            if not here.poll(30) or here.recv() != "ready":
                raise RuntimeError("a ping-pong side did not start")
        for here, _ in ends:
            here.send("go")
        got = [here.recv() if here.poll(60) else None for here, _ in ends]
        if None in got:
            raise RuntimeError("a ping-pong side did not finish (a frame lost?)")
    finally:
        for p in procs:
            p.join(5)
            if p.is_alive():
                p.kill()
    cpu = statistics.mean(c for c, _ in got) / PINGPONG * 1e6
    return cpu, got[0][1] / PINGPONG * 1e6


def _udp_wakeups() -> list[Figure]:
    """Frames that wake a waiting process: the case of every SITL step (bench_sitl's lockstep)."""
    try:
        from hal import netns

        netns.enter_private_netns()
    except Exception as exc:  # noqa: BLE001 - any failure means: skip, and say why
        return [Figure(f"udp_multicast ping-pong skipped: no private network namespace ({exc})", float("nan"), "-")]
    hal, public, bare = [], [], []
    try:
        for i in range(3):   # interleaved, best of 3 each
            hal.append(_pingpong(_hal_pair, 43900 + 3 * i))
            public.append(_pingpong(_public_pair, 43901 + 3 * i))
            bare.append(_pingpong(_bare_pair, 43902 + 3 * i))
    except Exception as exc:  # noqa: BLE001 - report it and go on with the other figures
        return [Figure(f"udp_multicast ping-pong failed: {str(exc)[:200]}", float("nan"), "-")]
    (h_cpu, h_rtt), (p_cpu, p_rtt), (b_cpu, b_rtt) = min(hal), min(public), min(bare)
    return [
        Figure("HAL udp_multicast ping-pong, 2 processes: CPU per frame sent+received (best of 3)", h_cpu,
               "us CPU", "bare python-can udp_multicast, the same", b_cpu),
        Figure("HAL udp_multicast ping-pong: round trip (wall)", h_rtt, "us", "bare python-can udp_multicast", b_rtt),
        Figure("HAL udp_multicast over python-can's public send/recv only: CPU per frame (best of 3)", p_cpu,
               "us CPU", "HAL udp_multicast, own I/O on python-can's fileno()", h_cpu),
    ]


def run() -> list[Figure]:
    channel = f"bench-hal-{os.getpid()}"
    hal_tx = open_bus(CanConfig("virtual", channel))
    hal_rx = open_bus(CanConfig("virtual", channel))
    bare_tx = can.Bus(interface="virtual", channel=channel + "-bare", receive_own_messages=False)
    bare_rx = can.Bus(interface="virtual", channel=channel + "-bare", receive_own_messages=False)
    data = codec.encode_imu(ImuSample(1, 0.1, -0.2, 0.3, 9.81), 0).data
    hal_us, bare_us, tuned_us = [], [], []
    try:
        _hal_round(hal_tx, hal_rx, 2000)
        _bare_round(bare_tx, bare_rx, 2000, data)
        # Short alternating blocks: both paths see the same machine load; the best block of
        # each is its cost with the least interference from other processes on the 2 cores.
        for _ in range(BLOCKS):
            hal_us.append(_hal_round(hal_tx, hal_rx, BLOCK) * 1e6)
            bare_us.append(_bare_round(bare_tx, bare_rx, BLOCK, data) * 1e6)
            tuned_us.append(_bare_tuned_round(bare_tx, bare_rx, BLOCK, data) * 1e6)
    finally:
        hal_tx.close()
        hal_rx.close()
        bare_tx.shutdown()
        bare_rx.shutdown()
    hal, bare = min(hal_us), min(bare_us)
    hal_med, bare_med = statistics.median(hal_us), statistics.median(bare_us)
    overhead = hal / bare - 1.0
    enc, dec = _codec_costs()
    ct_enc, ct_dec = _cantools_costs()
    ct_cost = bare + (ct_enc + ct_dec) * 1e6
    return [
        Figure("HAL send+recv+E2E per frame (virtual, best block)", hal, "us/frame",
               "bare python-can send+recv (virtual, best block)", bare, "ratio <= 1.25", hal <= 1.25 * bare),
        Figure("HAL overhead over bare python-can", overhead * 100.0, "%", target="<= 25", ok=overhead <= 0.25),
        Figure("HAL send+recv+E2E per frame (virtual, median block)", hal_med, "us/frame",
               "bare python-can send+recv (virtual, median block)", bare_med),
        Figure("HAL send+recv+E2E per frame (virtual, best block)", hal, "us/frame",
               "bare python-can, reused Message with bytes data", min(tuned_us)),
        Figure("HAL send+recv+E2E per frame (virtual, best block)", hal, "us/frame",
               "bare python-can send+recv + cantools encode/decode", ct_cost),
        Figure("codec encode_imu (with CRC)", enc * 1e6, "us/frame", "cantools Message.encode", ct_enc * 1e6),
        Figure("codec decode Imu (with CRC check)", dec * 1e6, "us/frame", "cantools Message.decode", ct_dec * 1e6),
        *_udp_wakeups(),
    ]


if __name__ == "__main__":
    from tools.bench import print_table

    print_table(run())
