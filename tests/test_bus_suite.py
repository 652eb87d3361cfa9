"""Back-to-back bus suite, run over every interface (as python-can's own back-to-back tests).

* ``virtual``: always.
* ``udp_multicast``: inside the test session's private network namespace
  (``private_netns`` fixture from conftest; skips with the reason otherwise).
* ``socketcan``: on ``vcan0`` when ``/sys/class/net/vcan0`` exists; marked
  ``socketcan`` so ``pytest tests/test_bus_suite.py -m socketcan`` runs only
  these (the QEMU guest of ``make test-vcan`` does exactly that).

Nothing here writes into the checkout (the guest sees it read-only).
"""
from __future__ import annotations

import itertools
import os
import pathlib
import time

import pytest

from hal import codec
from hal.bus import (
    CAN_ERR_BUSOFF,
    CAN_ERR_CNT,
    CAN_ERR_CRTL,
    CAN_ERR_CRTL_TX_PASSIVE,
    CAN_ERR_RESTARTED,
    BusHealth,
    CanBus,
    CanConfig,
    UnsafeNetworkError,
    error_frame,
    open_bus,
    resolve_auto,
    vcan0_available,
)
from hal.frames import (
    DriverState,
    EncoderSample,
    FaultFlags,
    FirmwareState,
    Frame,
    Heartbeat,
    ImuSample,
    MotorCommand,
    MotorStatus,
    NodeRole,
    SensorNodeState,
)
from base.errors import BusError, BusOffError

HAVE_VCAN0 = vcan0_available()
if HAVE_VCAN0 or not pathlib.Path("/sys/class/net/vcan0").exists():
    NO_VCAN_REASON = "no vcan0: run `make test-vcan` to run these in a QEMU guest"
else:
    NO_VCAN_REASON = ("vcan0 exists but not in this network namespace (the test session entered a private one): "
                      "run with DUALBEACON_TEST_NO_NETNS=1")
_UNIQUE = itertools.count()

INTERFACES = [
    pytest.param("virtual", id="virtual"),
    pytest.param("udp_multicast", id="udp_multicast", marks=pytest.mark.netns),
    pytest.param("socketcan", id="socketcan",
                 marks=[pytest.mark.socketcan, pytest.mark.skipif(not HAVE_VCAN0, reason=NO_VCAN_REASON)]),
]

# Every frame kind, with its golden payload (the same vectors as tests/test_codec.py).
GOLDEN = [
    (MotorCommand(1, 1.2345, -0.5, True), 0x021, "9613a50918fc0000"),
    (ImuSample(5, 0.1, -0.2, 9.81, -1.0), 0x0A2, "932f0338bfeac1f9"),
    (EncoderSample(2, 123456, -654321), 0x043, "db0740e2010f04f6"),
    (MotorStatus(2, DriverState.WATCHDOG_TRIPPED, FaultFlags.WATCHDOG | FaultFlags.ENCODER, 0.1, 0.2, 24.0),
     0x044, "0221c80090016009"),
    (Heartbeat(1, NodeRole.FIRMWARE, FirmwareState.BALANCING, 1000, 1), 0x03C, "0101e8030000"),
    (Heartbeat(3, NodeRole.MOTOR_DRIVER, DriverState.ARMED, 0xDEADBEEF, 1), 0x07D, "0101efbeadde"),
    (Heartbeat(2, NodeRole.IMU, SensorNodeState.OK, 123456, 1), 0x05E, "010140e20100"),
    (Heartbeat(4, NodeRole.ENCODERS, SensorNodeState.FAULT, 7, 1), 0x09F, "020107000000"),
]


def bus_config(interface: str) -> CanConfig:
    """A config private to one test (own virtual channel / own UDP port) where the interface allows."""
    n = next(_UNIQUE)
    if interface == "virtual":
        return CanConfig("virtual", f"suite-{os.getpid()}-{n}")
    if interface == "udp_multicast":
        return CanConfig("udp_multicast", "239.74.163.2", options={"port": 43200 + (os.getpid() + n) % 2000})
    return CanConfig("socketcan", "vcan0")


@pytest.fixture(params=INTERFACES)
def interface(request: pytest.FixtureRequest) -> str:
    if request.param == "udp_multicast":
        request.getfixturevalue("private_netns")
    return request.param


@pytest.fixture
def pair(interface: str):
    """Two buses on the same channel: (tx, rx)."""
    cfg = bus_config(interface)
    tx, rx = open_bus(cfg), open_bus(cfg)
    yield tx, rx
    tx.close()
    rx.close()


def recv_frames(bus: CanBus, n: int, timeout_s: float = 5.0, skip_errors: bool = True) -> list[Frame]:
    out: list[Frame] = []
    deadline = time.monotonic() + timeout_s
    while len(out) < n:
        f = bus.recv(max(0.0, deadline - time.monotonic()))
        if f is None:
            break
        if skip_errors and f.is_error_frame:
            continue
        out.append(f)
    return out


def test_round_trip_every_frame_kind(pair) -> None:
    tx, rx = pair
    for msg, arb, payload in GOLDEN:
        data = bytes.fromhex(payload)
        safety = codec.MESSAGES_BY_COMMAND[arb & codec.COMMAND_MASK].safety
        assert codec.encode(msg, codec.frame_counter(Frame(arb, data)) if safety else 0).data == data
        tx.send(Frame(arb, data))
    got = recv_frames(rx, len(GOLDEN))
    assert [(f.arbitration_id, f.data.hex(), f.is_extended_id, f.length) for f in got] == [
        (arb, payload, False, len(payload) // 2) for _, arb, payload in GOLDEN]
    for (msg, _, _), f in zip(GOLDEN, got):
        back = codec.decode(f)
        if isinstance(msg, EncoderSample):
            assert (back.left_counts, back.right_counts) == (msg.left_counts, msg.right_counts)
        else:
            assert back == msg
    assert tx.health().tx_frames == len(GOLDEN) and rx.health().rx_frames == len(GOLDEN)


def test_no_own_frames(pair) -> None:
    tx, rx = pair
    tx.send(codec.encode_imu(ImuSample(1, 0.0, 0.0, 0.0, 9.81), 0))
    assert len(recv_frames(rx, 1, 2.0)) == 1
    assert tx.recv(0.2) is None  # receive_own_messages=False on every backend


def test_burst_1000_in_order_no_loss_monotonic_timestamps(pair) -> None:
    tx, rx = pair
    n, chunk = 1000, 100  # chunks keep within the kernel's default socket receive buffers
    got: list[Frame] = []
    for start in range(0, n, chunk):
        for i in range(start, start + chunk):
            tx.send(codec.encode_encoders(EncoderSample(7, i, -i), i))
        got.extend(recv_frames(rx, chunk))
    assert len(got) == n
    rx_e2e = codec.E2EReceiver()
    decoded = [rx_e2e.accept(f) for f in got]
    assert [d.left_counts for d in decoded] == list(range(n))
    assert rx_e2e.accepted == n and rx_e2e.rejected == 0
    ts = [f.timestamp_s for f in got]
    assert all(b >= a for a, b in zip(ts, ts[1:]))
    assert abs(ts[-1] - time.time()) < 60.0  # epoch-based receive timestamps


def test_e2e_rejects_corrupted_frame_sent_raw(pair) -> None:
    tx, rx = pair
    good0 = codec.encode_imu(ImuSample(3, 0.5, 0.0, 0.0, 9.81), 0)
    good1 = codec.encode_imu(ImuSample(3, 0.5, 0.0, 0.0, 9.81), 1)
    corrupt = bytearray(good1.data)
    corrupt[4] ^= 0x10  # one payload bit flipped on the wire
    tx.send(good0)
    tx.send(Frame(good1.arbitration_id, bytes(corrupt)))
    tx.send(good1)
    e2e = codec.E2EReceiver()
    out = [e2e.accept(f) for f in recv_frames(rx, 3)]
    assert [o is not None for o in out] == [True, False, True]
    assert e2e.counts["bad_crc"] == 1 and e2e.accepted == 2


def test_counter_skip_unknown_id_wrong_length(pair) -> None:
    tx, rx = pair
    for c in (0, 1, 3, 4):  # 2 is lost
        tx.send(codec.encode_motor_command(MotorCommand(9, 0.1, 0.1, True), c))
    tx.send(Frame(9 << 5 | 9, bytes(8)))                       # command 9: not in the protocol
    enc = codec.encode_encoders(EncoderSample(9, 1, 2), 0)
    tx.send(Frame(enc.arbitration_id, enc.data[:6]))          # 6 bytes instead of 8
    e2e = codec.E2EReceiver()
    out = [e2e.accept(f) for f in recv_frames(rx, 6)]
    assert [o is not None for o in out] == [True, True, False, True, False, False]
    assert e2e.counts["skipped_counter"] == 1
    assert e2e.counts["unknown_id"] == 1
    assert e2e.counts["wrong_length"] == 1
    assert e2e.accepted == 3


def test_error_frames_and_bus_off_are_reported(pair) -> None:
    tx, rx = pair
    h0 = rx.health()
    assert isinstance(h0, BusHealth) and h0.state == "active" and not h0.bus_off and h0.error_frames == 0
    cnt = bytes([0, CAN_ERR_CRTL_TX_PASSIVE, 0, 0, 0, 0, 130, 7])
    tx.send(error_frame(CAN_ERR_CRTL | CAN_ERR_CNT, cnt))
    f = rx.recv(5.0)
    assert f is not None and f.is_error_frame
    h = rx.health()
    assert h.error_frames == 1 and h.state == "passive" and "controller" in (h.last_error or "")
    assert (h.tx_error_counter, h.rx_error_counter) == (130, 7)
    e2e = codec.E2EReceiver()
    assert e2e.accept(f) is None and e2e.counts["error_frame"] == 1

    tx.send(error_frame(CAN_ERR_BUSOFF))
    with pytest.raises(BusOffError):
        rx.recv(5.0)
    assert rx.health().bus_off and rx.health().state == "bus_off" and rx.health().error_frames == 2

    tx.send(error_frame(CAN_ERR_RESTARTED))
    f = rx.recv(5.0)
    assert f is not None and f.is_error_frame
    assert not rx.health().bus_off and rx.health().state == "active"
    # data still flows after the restart
    tx.send(codec.encode_heartbeat(Heartbeat(1, NodeRole.FIRMWARE, FirmwareState.STANDBY, 0)))
    assert len(recv_frames(rx, 1)) == 1


def test_a_frame_that_is_no_classic_can_frame_is_refused_clearly(pair) -> None:
    """An 11-bit id above 0x7FF, a 29-bit id above 0x1FFFFFFF, 9 data bytes: a BusError that says so, on
    every interface (python-can's virtual bus would carry them; udp_multicast had no group for them)."""
    tx, rx = pair
    for bad in (Frame(0x800, b""), Frame(0x20000000, b"", is_extended_id=True), Frame(0x21, bytes(9))):
        with pytest.raises(BusError, match="not a classic CAN frame"):
            tx.send(bad)
    tx.send(Frame(0x7FF, bytes(8)))          # the limits themselves are fine
    got = recv_frames(rx, 1)
    assert [(f.arbitration_id, f.data) for f in got] == [(0x7FF, bytes(8))]


def test_a_prepared_frame_arrives_as_a_sent_one(pair) -> None:
    """``prepare`` then ``send_prepared`` (the real-time firmware's encode-ahead, send-at-the-deadline)
    puts the same frames on the bus as ``send``, counted alike; a frame no classic CAN frame is refused
    at ``prepare``, and a prepared frame is not sent once the bus is closed."""
    tx, rx = pair
    ready = [tx.prepare(Frame(arb, bytes.fromhex(payload))) for _, arb, payload in GOLDEN]
    assert tx.health().tx_frames == 0                  # preparing sends nothing
    for p in ready:
        tx.send_prepared(p)
    tx.send_prepared(ready[0])                          # the same bytes again: a second frame
    got = recv_frames(rx, len(GOLDEN) + 1)
    assert [(f.arbitration_id, f.data.hex()) for f in got] == [
        (arb, payload) for _, arb, payload in GOLDEN + GOLDEN[:1]]
    assert tx.health().tx_frames == len(GOLDEN) + 1
    ext = tx.prepare(Frame(0x1ABCDEF, b"\x01\x02", is_extended_id=True))   # python-can's own path
    tx.send_prepared(ext)
    assert [(f.arbitration_id, f.data, f.is_extended_id) for f in recv_frames(rx, 1)] == [(0x1ABCDEF, b"\x01\x02", True)]
    for bad in (Frame(0x800, b""), Frame(0x21, bytes(9))):
        with pytest.raises(BusError, match="not a classic CAN frame"):
            tx.prepare(bad)
    tx.close()
    with pytest.raises(BusError, match="closed"):
        tx.send_prepared(ready[1])


def test_close_and_reopen(interface: str) -> None:
    cfg = bus_config(interface)
    tx = open_bus(cfg)
    rx = open_bus(cfg)
    with rx:
        tx.send(codec.encode_heartbeat(Heartbeat(2, NodeRole.IMU, SensorNodeState.OK, 1)))
        assert len(recv_frames(rx, 1)) == 1
    assert rx.closed and rx.health().state == "closed"
    rx.close()  # idempotent
    with pytest.raises(BusError):
        rx.recv(0.0)
    with pytest.raises(BusError):
        rx.send(Frame(0x3C, bytes(6)))
    with open_bus(cfg) as rx2:
        tx.send(codec.encode_heartbeat(Heartbeat(2, NodeRole.IMU, SensorNodeState.OK, 2)))
        got = recv_frames(rx2, 1)
        assert len(got) == 1 and codec.decode(got[0]).uptime_ms == 2
    tx.close()


def test_unfiltered_receiver_gets_every_id(pair) -> None:
    """With no filters every standard id arrives, the edges and ids outside the protocol included
    (on udp_multicast each id has its own group, and an unfiltered socket is in all 2048)."""
    tx, rx = pair
    ids = [0x000, 0x001, 0x3FF, 0x400, 0x7FE, 0x7FF, 9 << 5 | 9]
    for arb in ids:
        tx.send(Frame(arb, bytes([arb & 0xFF])))
    tx.send(Frame(0x1ABCDE, bytes(2), is_extended_id=True))
    got = recv_frames(rx, len(ids) + 1)
    assert [(f.arbitration_id, f.is_extended_id) for f in got] == [(a, False) for a in ids] + [(0x1ABCDE, True)]


def test_filters_act_below_python_where_the_os_can(pair) -> None:
    """Filtered frames never reach python-can on socketcan (CAN_RAW_FILTER) and udp_multicast (group
    memberships): the interface's own ``recv``, under the HAL, sees only the passing frame. Extended-id
    frames still pass, and ``set_filters(None)`` receives everything again."""
    tx, rx = pair
    rx.set_filters([(0x0A2, 0x7FF), (0x040, 0x7F0)])
    assert rx.kernel_filtered == (rx.interface != "virtual")
    for k in range(30):
        tx.send(Frame(0x0A3, bytes([k])))            # filtered out
        tx.send(Frame(0x050, bytes([k])))            # filtered out (0x050 & 0x7F0 != 0x040)
    tx.send(Frame(0x04C, b"\x01"))                   # passes the mask pair
    tx.send(Frame(0x0A2, b"\x02"))                   # passes the exact pair
    tx.send(Frame(0x1ABCDE, b"\x03", is_extended_id=True))
    if rx.kernel_filtered:
        raw = []
        deadline = time.monotonic() + 5.0
        while len(raw) < 3 and time.monotonic() < deadline:
            m = rx._bus.recv(0.2)  # white box: python-can's bus, below the HAL's own checks
            if m is not None:
                raw.append(m.arbitration_id)
        assert raw == [0x04C, 0x0A2, 0x1ABCDE], [hex(a) for a in raw]
    else:
        got = recv_frames(rx, 3)
        assert [f.arbitration_id for f in got] == [0x04C, 0x0A2, 0x1ABCDE]
    assert rx.recv(0.1) is None
    rx.set_filters(None)
    assert not rx.kernel_filtered
    tx.send(Frame(0x0A3, b"\x04"))
    assert [f.arbitration_id for f in recv_frames(rx, 1)] == [0x0A3]


def test_recv_timeout_is_honoured(pair) -> None:
    _, rx = pair
    t0 = time.monotonic()
    assert rx.recv(0.05) is None
    dt = time.monotonic() - t0
    assert 0.04 <= dt < 0.5
    t0 = time.monotonic()
    assert rx.recv(0.0) is None
    assert time.monotonic() - t0 < 0.05


def test_open_bus_reports_its_choice(interface: str) -> None:
    cfg = bus_config(interface)
    with open_bus(cfg) as bus:
        assert (bus.interface, bus.channel, bus.reason) == (interface, cfg.channel, "configured")


def test_auto_pick(private_netns) -> None:
    iface, channel, reason = resolve_auto(CanConfig())
    if HAVE_VCAN0:
        assert (iface, channel) == ("socketcan", "vcan0") and "vcan0" in reason
    else:
        assert (iface, channel) == ("udp_multicast", "239.74.163.2") and "namespace" in reason
        with open_bus({"interface": "auto", "options": {"port": 43113}}) as bus:
            assert bus.interface == "udp_multicast" and bus.reason == reason


def test_udp_multicast_refused_on_host_network(monkeypatch: pytest.MonkeyPatch) -> None:
    from hal import netns

    monkeypatch.setattr(netns, "in_private_netns", lambda: False)
    with pytest.raises(UnsafeNetworkError, match="host network namespace"):
        open_bus({"interface": "udp_multicast"})


def test_udp_multicast_channel_needs_room_for_the_id_groups(private_netns) -> None:
    from hal.bus import id_group

    assert id_group("239.74.163.2", 0) == "239.74.163.3" and id_group("239.74.163.2", 0x7FF) == "239.74.171.2"
    for channel, why in (("239.255.255.250", "groups after it"), ("10.0.0.1", "groups after it"),
                         ("ff02::1", "not an IPv4 multicast group"), ("can0", "not an IPv4 multicast group")):
        with pytest.raises(BusError, match=why):
            open_bus(CanConfig("udp_multicast", channel, options={"port": 43113}))


def test_udp_multicast_drops_malformed_datagrams(private_netns) -> None:
    """Anything can send a datagram to a udp_multicast group. One that is no python-can frame is
    counted and dropped; the receive goes on to the next frame and never raises."""
    import socket

    import msgpack

    from hal.bus import id_group

    cfg = bus_config("udp_multicast")
    tx, rx = open_bus(cfg), open_bus(cfg)
    try:
        group = (id_group(cfg.channel, 0x021), int(cfg.options["port"]))
        bad = [b"\xc1 not msgpack", msgpack.packb(42), msgpack.packb({"arbitration_id": 0x21, "colour": "red"}),
               msgpack.packb({"arbitration_id": 0x21, "dlc": 99, "data": b"\0" * 8, "is_extended_id": False}), b""]
        with socket.socket(socket.AF_INET, socket.SOCK_DGRAM) as raw:
            raw.setsockopt(socket.IPPROTO_IP, socket.IP_MULTICAST_TTL, 1)
            for datagram in bad:
                raw.sendto(datagram, group)
        good = codec.encode_motor_command(MotorCommand(1, 0.5, -0.5, True), 3)
        tx.send(good)
        t0 = time.monotonic()
        got = rx.recv(2.0)
        assert got is not None and got.arbitration_id == good.arbitration_id and got.data == good.data
        assert time.monotonic() - t0 < 1.0
        h = rx.health()
        assert h.rx_malformed == len(bad), h
        assert h.rx_errors == 0 and h.state == "active" and h.rx_frames == 1
        assert "malformed datagram" in (h.last_error or "")
        assert rx.recv(0.05) is None   # the deadline still holds with nothing left
    finally:
        tx.close()
        rx.close()


def test_udp_multicast_raises_the_membership_limit_or_says_how(private_netns, monkeypatch: pytest.MonkeyPatch) -> None:
    """An unfiltered udp_multicast socket joins 2049 groups. In a namespace still at the kernel's default
    of 20 the adapter raises ``net.ipv4.igmp_max_memberships`` (root in a private namespace may); where
    it cannot, opening fails with the sysctl to run."""
    from hal import netns

    limit = netns.IGMP_MAX_MEMBERSHIPS
    before = limit.read_text()
    try:
        limit.write_text("20")
        with open_bus(bus_config("udp_multicast")) as bus:
            assert int(limit.read_text()) == netns.MEMBERSHIPS_WANTED
            bus.set_filters([(0x20, 0x7E0)])  # 32 groups
        limit.write_text("20")
        monkeypatch.setattr(netns, "raise_membership_limit", lambda wanted=0: False)  # as a non-root namespace
        with pytest.raises(BusError, match="igmp_max_memberships=4096"):
            open_bus(bus_config("udp_multicast"))
    finally:
        limit.write_text(before)


def test_unknown_interface_and_bad_config() -> None:
    with pytest.raises(BusError, match="unknown CAN interface"):
        open_bus({"interface": "no_such_interface"})
    from base.errors import ConfigError

    with pytest.raises(ConfigError, match="can.bitrate"):
        CanConfig.from_mapping({"interface": "socketcan", "bitrate": -5})
    with pytest.raises(ConfigError, match="can.speed"):
        CanConfig.from_mapping({"speed": 1})


@pytest.mark.parametrize("suffix", [".log", ".asc", ".csv"])
def test_frame_log_writer_round_trip(tmp_path: pathlib.Path, suffix: str) -> None:
    from hal.bus import FrameLogWriter, read_frame_log

    frames = [Frame(arb, bytes.fromhex(payload), 1_700_000_000.0 + i * 0.001)
              for i, (_, arb, payload) in enumerate(GOLDEN)]
    path = tmp_path / f"cap{suffix}"
    with FrameLogWriter(path, channel="vcan0") as w:
        for f in frames:
            w.write(f)
    assert w.frames == len(frames)
    back = list(read_frame_log(path))
    assert [(f.arbitration_id, f.data) for f in back] == [(f.arbitration_id, f.data) for f in frames]
    if suffix == ".log":  # candump -L format, as `cantools decode -m 0x1f` reads it
        first = path.read_text().splitlines()[0]
        assert first.startswith("(1700000000.000000) vcan0 021#9613A50918FC0000")  # + python-can's " R"
    with pytest.raises(BusError, match="unsupported"):
        FrameLogWriter(tmp_path / "x.txt")

