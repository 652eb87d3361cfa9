"""hal.car_io: the firmware's CarIO and the plant's PlantBusIO over real python-can buses."""
from __future__ import annotations

import itertools
import os
import time

import pytest

from hal import codec, quantise
from hal.bus import CAN_ERR_BUSOFF, CanConfig, error_frame, open_bus
from hal.car_io import CarIO, PlantBusIO, SensorSet
from hal.frames import (
    DriverState,
    EncoderSample,
    FaultFlags,
    FirmwareState,
    Frame,
    ImuSample,
    MotorCommand,
    MotorStatus,
    NodeRole,
)
from base.errors import BusOffError, ProtocolError

_UNIQUE = itertools.count()


@pytest.fixture(params=["virtual", pytest.param("udp_multicast", marks=pytest.mark.netns)])
def cfg(request: pytest.FixtureRequest) -> CanConfig:
    n = next(_UNIQUE)
    if request.param == "udp_multicast":
        request.getfixturevalue("private_netns")
        return CanConfig("udp_multicast", "239.74.163.2", options={"port": 45200 + (os.getpid() + n) % 2000})
    return CanConfig("virtual", f"cario-{os.getpid()}-{n}")


@pytest.fixture
def buses(cfg: CanConfig):
    """(plant bus, bus of car 1, bus of car 2, bus of car 3): one bus per process-to-be."""
    opened = [open_bus(cfg) for _ in range(4)]
    yield opened
    for b in opened:
        b.close()


def imu(node: int, k: int) -> ImuSample:
    return ImuSample(node, 0.01 * k, -0.003 * k, 0.1 + 0.001 * k, 9.81)


def test_lockstep_three_cars(buses) -> None:
    plant_bus, *car_buses = buses
    nodes = (1, 2, 3)
    plant = PlantBusIO(plant_bus, nodes)
    cars = [CarIO(b, n) for b, n in zip(car_buses, nodes)]
    for k in range(60):  # > 16 steps: counters wrap
        for n in nodes:
            plant.send_sensors(n, imu(n, k), EncoderSample(n, 1000 * n + k, -k))
        for car in cars:
            s = car.read_sensors(2.0)
            assert isinstance(s, SensorSet)
            assert s.imu.node_id == s.encoders.node_id == car.node_id
            q = quantise.quantise_imu(*(v for v in (imu(car.node_id, k).gyro_pitch_rad_s,
                                                     imu(car.node_id, k).gyro_yaw_rad_s,
                                                     imu(car.node_id, k).accel_x_m_s2,
                                                     imu(car.node_id, k).accel_z_m_s2)))
            assert (s.imu.gyro_pitch_rad_s, s.imu.gyro_yaw_rad_s, s.imu.accel_x_m_s2, s.imu.accel_z_m_s2) == \
                tuple(float(x) for x in q)
            assert (s.encoders.left_counts, s.encoders.right_counts) == (1000 * car.node_id + k, -k)
            car.write_motor(MotorCommand(car.node_id, 0.01 * k, -0.01 * k, True))
        got = plant.recv_commands(2.0)
        assert sorted(c.node_id for c in got) == list(nodes)
        for c in got:
            assert c.torque_left_nm == float(quantise.quantise_motor_command(0.01 * k, 0.0)[0])
    for car in cars:
        assert sum(car.rejected.values()) == 0
        # the other two cars' IMU + encoder frames, and (some still queued) their motor commands
        assert 2 * 2 * 60 <= car.foreign_frames <= 2 * 3 * 60
    assert sum(plant.rejected.values()) == 0
    assert set(plant.last_command) == set(nodes)


def test_read_sensors_timeout_keeps_partial_set(buses) -> None:
    plant_bus, car_bus, *_ = buses
    plant = PlantBusIO(plant_bus, [4])
    car = CarIO(car_bus, 4)
    t0 = time.monotonic()
    assert car.read_sensors(0.05) is None
    assert 0.04 <= time.monotonic() - t0 < 0.5
    # only the IMU frame arrives: no set yet
    plant.bus.send(codec.encode_imu(imu(4, 1), 0))
    assert car.read_sensors(0.1) is None
    plant.bus.send(codec.encode_encoders(EncoderSample(4, 5, 6), 0))
    s = car.read_sensors(2.0)
    assert s is not None and s.encoders.left_counts == 5 and s.imu.gyro_pitch_rad_s == pytest.approx(0.01)
    assert car.read_sensors(0.0) is None  # consumed: the next set needs fresh frames


def test_encoder_counts_unwrap_across_24_bit_wrap(buses) -> None:
    plant_bus, car_bus, *_ = buses
    plant = PlantBusIO(plant_bus, [5])
    car = CarIO(car_bus, 5)
    start = 2**23 - 3
    seen = []
    for k in range(8):
        plant.send_sensors(5, imu(5, k), EncoderSample(5, start + 1000 * k, -start - 1000 * k))
        s = car.read_sensors(2.0)
        assert s is not None
        seen.append((s.encoders.left_counts, s.encoders.right_counts))
    assert seen[0] == (start, -start)  # first frame taken as is
    assert seen == [(start + 1000 * k, -start - 1000 * k) for k in range(8)]


def test_status_heartbeats_and_rejections(buses) -> None:
    plant_bus, car_bus, *_ = buses
    plant = PlantBusIO(plant_bus, [6])
    car = CarIO(car_bus, 6)
    plant.send_status(MotorStatus(6, DriverState.WATCHDOG_TRIPPED, FaultFlags.WATCHDOG, 0.0, 0.0, 24.0))
    plant.send_heartbeat(6, NodeRole.MOTOR_DRIVER, DriverState.ARMED, 1234)
    good = codec.encode_imu(imu(6, 1), 0)
    plant.bus.send(Frame(good.arbitration_id, bytes([good.data[0] ^ 0x55]) + good.data[1:]))  # bad CRC
    plant.bus.send(Frame(6 << 5 | 9, bytes(8)))                                             # unknown id
    plant.send_sensors(6, imu(6, 2), EncoderSample(6, 1, 1))
    s = car.read_sensors(2.0)
    assert s is not None and s.imu.gyro_pitch_rad_s == pytest.approx(0.02)
    assert car.last_status is not None and car.last_status.state is DriverState.WATCHDOG_TRIPPED
    assert car.last_status.fault_flags == FaultFlags.WATCHDOG
    assert car.heartbeats[NodeRole.MOTOR_DRIVER].uptime_ms == 1234
    assert car.rejected["bad_crc"] == 1 and car.rejected["unknown_id"] == 1
    car.send_heartbeat(FirmwareState.BALANCING)
    assert plant.recv_commands(0.2, until_all=False) == []
    hb = plant.firmware_heartbeats[6]
    assert hb.state is FirmwareState.BALANCING and hb.protocol_version == codec.PROTOCOL_VERSION


def test_recv_commands_deadline_with_a_dead_firmware(buses) -> None:
    plant_bus, car_bus, *_ = buses
    plant = PlantBusIO(plant_bus, [1, 2])
    car = CarIO(car_bus, 1)
    car.write_motor(MotorCommand(1, 0.5, 0.5, True))
    t0 = time.monotonic()
    got = plant.recv_commands(0.1)  # car 2 never answers
    dt = time.monotonic() - t0
    assert [c.node_id for c in got] == [1]
    assert 0.09 <= dt < 0.6


def test_queued_commands_come_with_their_receive_times(buses) -> None:
    """The real-time plant integrates each period after the fact from these times, so they must be the
    receive clock's (epoch based, as the interfaces stamp frames), in arrival order; other frames are
    handled but not returned."""
    plant_bus, car1_bus, car2_bus, _ = buses
    plant = PlantBusIO(plant_bus, [1, 2])
    car1, car2 = CarIO(car1_bus, 1), CarIO(car2_bus, 2)
    assert plant.queued_commands() == []
    t0 = time.time()
    car1.write_motor(MotorCommand(1, 0.25, -0.25, True))
    car1.send_heartbeat(FirmwareState.BALANCING)
    time.sleep(0.02)
    car2.write_motor(MotorCommand(2, 0.5, 0.5, True))
    time.sleep(0.05)
    got = plant.queued_commands()
    t1 = time.time()
    assert [(c.node_id, c.torque_left_nm) for c, _ in got] == [(1, 0.25), (2, 0.5)]
    (_, rx1), (_, rx2) = got
    assert t0 - 0.01 <= rx1 and rx1 + 0.015 <= rx2 <= t1 + 0.01, (t0, rx1, rx2, t1)
    assert plant.firmware_heartbeats[1].state is FirmwareState.BALANCING
    assert plant.queued_commands() == []


def test_next_commands_keeps_a_fast_firmwares_next_command(buses) -> None:
    """Lockstep with one step in flight: car 1 answers step k+1 before car 2 answers step k. Each call
    hands out one command per car, in order, and the early one waits for the next call."""
    plant_bus, bus1, bus2, _ = buses
    plant = PlantBusIO(plant_bus, [1, 2])
    car1, car2 = CarIO(bus1, 1), CarIO(bus2, 2)
    car1.write_motor(MotorCommand(1, 0.1, 0.1, True))   # car 1, step k
    car1.write_motor(MotorCommand(1, 0.2, 0.2, True))   # car 1, step k+1
    car2.write_motor(MotorCommand(2, 0.3, 0.3, True))   # car 2, step k
    cmds, missing = plant.next_commands(2.0)
    assert missing == []
    assert [(c.node_id, c.torque_left_nm) for c in cmds] == [(1, pytest.approx(0.1, abs=1e-3)),
                                                             (2, pytest.approx(0.3, abs=1e-3))]
    # step k+1: car 1's is already here; car 2 is dead
    t0 = time.monotonic()
    cmds, missing = plant.next_commands(0.1)
    assert time.monotonic() - t0 >= 0.09
    assert [(c.node_id, c.torque_left_nm) for c in cmds] == [(1, pytest.approx(0.2, abs=1e-3))]
    assert missing == [2]
    # car 2 answers late; its command is the next, and car 1's queue is empty again
    car2.write_motor(MotorCommand(2, 0.4, 0.4, True))
    cmds, missing = plant.next_commands(0.1)
    assert [c.node_id for c in cmds] == [2] and missing == [1]
    assert sum(plant.rejected.values()) == 0


def test_write_motor_checks_node_and_counter_sequence(buses) -> None:
    plant_bus, car_bus, *_ = buses
    car = CarIO(car_bus, 7)
    with pytest.raises(ProtocolError):
        car.write_motor(MotorCommand(8, 0.0, 0.0, True))
    with pytest.raises(ProtocolError):
        car.write_motor(MotorCommand(7, float("nan"), 0.0, True))
    for _ in range(20):
        car.write_motor(MotorCommand(7, 0.0, 0.0, False))
    frames = []
    while len(frames) < 20:
        f = plant_bus.recv(2.0)
        assert f is not None
        frames.append(f)
    assert [codec.frame_counter(f) for f in frames] == [i % 16 for i in range(20)]


def test_a_prepared_command_never_sent_leaves_no_counter_gap(buses) -> None:
    """The real-time firmware encodes each command when it computes it and sends it at its deadline.
    The rolling counter advances only on the send, so a command prepared and dropped (the loop
    stopped in between) does not make the driver drop the next one as a skipped counter."""
    plant_bus, car_bus, *_ = buses
    plant = PlantBusIO(plant_bus, [7])
    car = CarIO(car_bus, 7)
    with pytest.raises(ProtocolError):
        car.prepare_motor(MotorCommand(8, 0.0, 0.0, True))
    car.send_motor(car.prepare_motor(MotorCommand(7, 0.1, 0.1, True)))
    car.prepare_motor(MotorCommand(7, 0.2, 0.2, True))          # never sent
    car.send_motor(car.prepare_motor(MotorCommand(7, 0.3, 0.3, True)))
    car.write_motor(MotorCommand(7, 0.0, 0.0, False))
    got = []
    deadline = time.monotonic() + 2.0
    while len(got) < 3 and time.monotonic() < deadline:
        got += plant.recv_commands(0.2, until_all=False)
    assert [(round(c.torque_left_nm, 3), c.enable) for c in got] == [(0.1, True), (0.3, True), (0.0, False)]
    assert sum(plant.rejected.values()) == 0, plant.rejected


def test_bus_off_reaches_the_firmware(buses) -> None:
    plant_bus, car_bus, *_ = buses
    car = CarIO(car_bus, 3)
    plant_bus.send(error_frame(CAN_ERR_BUSOFF))
    with pytest.raises(BusOffError):
        car.read_sensors(2.0)
    assert car.health().bus_off


def test_bad_node_ids() -> None:
    with open_bus(CanConfig("virtual", f"bad-{os.getpid()}")) as bus:
        for bad in (0, 64):
            with pytest.raises(ProtocolError):
                CarIO(bus, bad)
            with pytest.raises(ProtocolError):
                PlantBusIO(bus, [1, bad])
        with pytest.raises(ProtocolError):
            PlantBusIO(bus, [1, 1])
        plant = PlantBusIO(bus, [1])
        with pytest.raises(ProtocolError):
            plant.send_sensors(2, imu(2, 0), EncoderSample(2, 0, 0))


def test_node_filters_pass_only_the_own_node(buses) -> None:
    """With ``filter_own_node`` a car sees none of the other cars' frames; error frames still pass."""
    from hal.bus import error_frame
    from hal.car_io import node_filters

    plant_bus, car_bus, *_ = buses
    assert node_filters([3]) == [(3 << 5, 0x7E0)]
    # less the firmware's own commands (MotorCommand 1, HeartbeatFirmware 28): 30 exact ids
    own = codec.commands_sent_by("Firmware")
    assert own == {1, 28}
    assert node_filters([3], own) == [(3 << 5 | c, 0x7FF) for c in range(32) if c not in (1, 28)]
    assert codec.commands_sent_by("MotorDriver", "ImuNode", "EncoderNode") == {2, 3, 4, 29, 30, 31}
    with pytest.raises(ProtocolError, match="no DBC node"):
        codec.commands_sent_by("Firmwre")
    plant = PlantBusIO(plant_bus, [3, 4])
    car = CarIO(car_bus, 4)
    car.filter_own_node()
    for k in range(20):
        for node in (3, 4):
            plant.send_sensors(node, imu(node, k), EncoderSample(node, k, -k))
        s = car.read_sensors(2.0)
        assert s is not None and s.imu.node_id == 4
    assert car.foreign_frames == 0
    assert car_bus.health().rx_frames == 40  # node 4's 20 IMU + 20 encoder frames, none of node 3's
    # a drain (timeout 0, as the real-time firmware reads) goes past the filtered frames to its own
    for node in (3, 3, 4):
        plant.send_sensors(node, imu(node, 50), EncoderSample(node, 50, 0))
    time.sleep(0.1)
    s = car.read_sensors(0.0)
    assert s is not None and s.imu.node_id == 4, "read_sensors(0) stopped at another car's frame"
    car.bus.set_filters(None)
    plant.send_sensors(3, imu(3, 99), EncoderSample(3, 0, 0))
    plant.send_sensors(4, imu(4, 99), EncoderSample(4, 0, 0))
    assert car.read_sensors(2.0) is not None
    assert car.foreign_frames == 2
    if plant_bus.interface == "virtual":  # error frames can be injected on the virtual bus only
        car.filter_own_node()
        plant_bus.send(error_frame(0x004, bytes([0, 0x04, 0, 0, 0, 0, 0, 0])))  # controller: rx warning
        deadline = time.monotonic() + 2.0
        while car_bus.health().error_frames == 0 and time.monotonic() < deadline:
            car_bus.recv(0.05)
        assert car_bus.health().error_frames == 1


def test_sensor_set_periods_count_lost_and_unread_samples(buses) -> None:
    """``SensorSet.periods`` counts sample periods from the IMU counters: 1 per set, 3 after a lost IMU
    frame (the next one is dropped as a skipped counter, the one after resynchronises), and
    ``latest_sensors`` adds the periods of the sets it drops."""
    from firmware_py.sensor_stream import latest_sensors

    plant_bus, car_bus, *_ = buses
    car = CarIO(car_bus, 5)

    def send(k: int, with_imu: bool = True) -> None:
        if with_imu:
            plant_bus.send(codec.encode_imu(imu(5, k), k & 15))
        plant_bus.send(codec.encode_encoders(EncoderSample(5, 10 * k, 0), k & 15))

    send(0)
    send(1)
    assert [car.read_sensors(2.0).periods for _ in range(2)] == [1, 1]
    send(2, with_imu=False)        # IMU frame 2 lost on the bus
    send(3)                        # IMU 3: a skipped counter, dropped (the receiver resynchronises on it)
    send(4)
    s = car.read_sensors(2.0)
    # (the set completes at IMU 4, with encoder 3: the newest of each that had arrived)
    assert s is not None and s.imu.gyro_pitch_rad_s == pytest.approx(0.04) and s.periods == 3, s
    assert car.rejected["skipped_counter"] == 1
    for k in range(5, 8):          # three sets queued before the firmware reads
        send(k)
    time.sleep(0.2)                # (udp_multicast: let the kernel deliver them)
    s = latest_sensors(car)
    assert s is not None and s.imu.gyro_pitch_rad_s == pytest.approx(0.07) and s.periods == 3, s
    assert latest_sensors(car) is None


def test_a_lost_imu_frame_does_not_skew_the_pairing(buses) -> None:
    """Sample instants 5 ms apart, IMU frame 4 lost (and IMU 5 dropped as a skipped counter). Pairing
    the newest of each, every later set takes the IMU of one instant and the encoders of the one
    before, since a set completes at the IMU frame (the negative control, ``sample_period_s=None``).
    With the sample period the pairs stay aligned: the encoder sample a period older is set aside."""
    plant_bus, old_bus, new_bus, _ = buses
    period = 0.005
    old, new = CarIO(old_bus, 5), CarIO(new_bus, 5, sample_period_s=period)
    for k in range(12):
        if k != 4:
            plant_bus.send(codec.encode_imu(imu(5, k), k & 15))
        plant_bus.send(codec.encode_encoders(EncoderSample(5, 10 * k, 0), k & 15))
        time.sleep(period)

    def pairs(car: CarIO) -> list[tuple[int, int]]:
        out = []
        while (s := car.read_sensors(0.5)) is not None:
            out.append((round(s.imu.gyro_pitch_rad_s / 0.01), s.encoders.left_counts // 10))
        return out

    assert pairs(old) == [(0, 0), (1, 1), (2, 2), (3, 3), (6, 5), (7, 6), (8, 7), (9, 8), (10, 9), (11, 10)]
    assert pairs(new) == [(0, 0), (1, 1), (2, 2), (3, 3), (6, 6), (7, 7), (8, 8), (9, 9), (10, 10), (11, 11)]
    assert (old.unpaired_samples, new.unpaired_samples) == (0, 1)
    with pytest.raises(ProtocolError, match="sample_period_s"):
        CarIO(new_bus, 5, sample_period_s=0.0)


@pytest.mark.parametrize("phase", [0.3, 0.6, 0.9])
def test_nodes_at_any_phase_still_pair(buses, phase: float) -> None:
    """The IMU and encoder nodes of a real car run on their own clocks: the encoders may lag the IMU
    by any part of a period. With the sample period given, sets still come every period (a window
    under half a period would pair none at a phase near one half)."""
    plant_bus, car_bus, _, _ = buses
    period = 0.005
    car = CarIO(car_bus, 5, sample_period_s=period)
    n = 12
    for k in range(n):
        plant_bus.send(codec.encode_imu(imu(5, k), k & 15))
        time.sleep(phase * period)
        plant_bus.send(codec.encode_encoders(EncoderSample(5, 10 * k, 0), k & 15))
        time.sleep((1.0 - phase) * period)
    got = []
    while (s := car.read_sensors(0.5)) is not None:
        got.append((round(s.imu.gyro_pitch_rad_s / 0.01), s.encoders.left_counts // 10))
    assert len(got) >= n - 3, got
    assert all(0 <= a - b <= 1 for a, b in got), got  # the newest of each, at most one instant apart
