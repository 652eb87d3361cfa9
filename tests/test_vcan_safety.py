"""Safety paths on a real SocketCAN ``vcan0`` (the ``safety`` step of ``make test-vcan``).

* A frame with a bad CRC, injected from outside the project with ``cansend``
  (can-utils), is rejected by the HAL's E2E receiver and counted as
  ``bad_crc``; good frames around it are accepted.
* Bus errors reach the HAL: ``ip link set vcan0 down`` under an open bus makes
  sending fail with :class:`base.errors.BusError` (not a hang, not silence).

They need a real ``vcan0``: the QEMU guest of ``make test-vcan`` has one; on a
host whose kernel has vcan, the fixture makes one in the test session's own
network namespace (root). Elsewhere they skip, saying so.
"""
from __future__ import annotations

import os
import pathlib
import shutil
import socket
import subprocess
import time

import pytest

ROOT = pathlib.Path(__file__).resolve().parent.parent
CHANNEL = "vcan0"
ARPHRD_CAN = 280
HOW = "run `make test-vcan` (QEMU guest with a real vcan0) or `dualbeacon vcan up` on a kernel with vcan"


def _is_can(name: str) -> bool:
    try:
        return int(pathlib.Path(f"/sys/class/net/{name}/type").read_text()) == ARPHRD_CAN
    except (OSError, ValueError):
        return False


def _try_make_vcan0() -> str | None:
    """Make vcan0 in this network namespace if it can be done; the reason when it cannot."""
    if _is_can(CHANNEL):
        subprocess.run(["ip", "link", "set", "up", CHANNEL], capture_output=True)
        return None
    try:
        socket.socket(socket.AF_CAN, socket.SOCK_RAW, socket.CAN_RAW).close()
    except (OSError, AttributeError) as exc:
        if not any(pathlib.Path(f"/lib/modules/{os.uname().release}").rglob("vcan.ko*")):
            return f"this kernel has no SocketCAN ({exc})"
    if os.geteuid() != 0 or shutil.which("ip") is None:
        return f"no {CHANNEL} here, and making one needs root and iproute2"
    if shutil.which("modprobe"):
        subprocess.run(["modprobe", "vcan"], capture_output=True)
    for cmd in (["ip", "link", "add", "dev", CHANNEL, "type", "vcan"], ["ip", "link", "set", "up", CHANNEL]):
        r = subprocess.run(cmd, capture_output=True, text=True)
        if r.returncode != 0:
            return f"`{' '.join(cmd)}` failed: {r.stderr.strip()}"
    return None


_REASON = _try_make_vcan0()
pytestmark = [
    pytest.mark.socketcan,
    pytest.mark.skipif(_REASON is not None, reason=f"needs a real {CHANNEL}: {_REASON}; {HOW}"),
]


def _cansend(arbitration_id: int, data: bytes, extended: bool = False) -> None:
    """Send one frame with can-utils' ``cansend`` (a sender the project did not write)."""
    frame = f"{arbitration_id:08X}#{data.hex().upper()}" if extended else f"{arbitration_id:03X}#{data.hex().upper()}"
    r = subprocess.run(["cansend", CHANNEL, frame], capture_output=True, text=True, timeout=10)
    assert r.returncode == 0, f"cansend {CHANNEL} {frame}: {r.stderr.strip()}"


def _link(state: str) -> None:
    subprocess.run(["ip", "link", "set", state, CHANNEL], check=True, timeout=10)


@pytest.fixture
def car():
    """The HAL's view of car 3 on the real vcan0 (``hal.bus.open_bus`` + ``hal.car_io.CarIO``); vcan0 is left up."""
    from hal.bus import open_bus
    from hal.car_io import CarIO

    bus = open_bus({"interface": "socketcan", "channel": CHANNEL})
    try:
        assert bus.interface == "socketcan" and bus.channel == CHANNEL
        yield CarIO(bus, node_id=3)
    finally:
        bus.close()
        _link("up")


def _settle() -> None:
    time.sleep(0.2)  # cansend has returned; let the kernel deliver to our socket


def test_bad_crc_injected_with_cansend_is_rejected_and_counted(car) -> None:
    from hal import codec
    from hal.frames import EncoderSample, ImuSample

    imu = ImuSample(node_id=3, gyro_pitch_rad_s=0.25, gyro_yaw_rad_s=-0.5, accel_x_m_s2=1.0, accel_z_m_s2=9.8)
    good0 = codec.encode_imu(imu, counter=0)
    good1 = codec.encode_imu(ImuSample(3, 0.5, -0.5, 1.0, 9.8), counter=1)
    bad1 = bytes((good1.data[0] ^ 0x5A,)) + good1.data[1:]  # counter 1, CRC corrupted
    bad_as_good_decodes = codec.E2EReceiver().accept(type(good1)(good1.arbitration_id, bad1))
    assert bad_as_good_decodes is None  # the corruption really breaks the CRC
    enc = codec.encode_encoders(EncoderSample(3, 100, -100), counter=0)
    for frame_id, data in ((good0.arbitration_id, good0.data), (good0.arbitration_id, bad1),
                           (good1.arbitration_id, good1.data), (enc.arbitration_id, enc.data)):
        _cansend(frame_id, data)
    sensors = car.read_sensors(timeout_s=5.0)
    assert sensors is not None, "the good IMU and encoder frames sent with cansend did not reach the HAL"
    assert car.rejected["bad_crc"] == 1, car.rejected
    assert sum(car.rejected.values()) == 1, car.rejected
    assert abs(sensors.imu.gyro_pitch_rad_s - 0.5) < 0.002, "the frame after the bad one must be accepted"
    assert sensors.encoders.left_counts == 100
    assert car.health().rx_frames == 4


def test_repeated_counter_unknown_id_and_wrong_length_are_counted(car) -> None:
    from hal import codec
    from hal.frames import ImuSample

    f = codec.encode_imu(ImuSample(3, 0.1, 0.0, 0.0, 9.8), counter=5)
    _cansend(f.arbitration_id, f.data)
    _cansend(f.arbitration_id, f.data)                      # the same counter again (a replay)
    _cansend(3 << codec.NODE_SHIFT | 0x0F, bytes(8))          # command 15 is not in the protocol
    _cansend(f.arbitration_id, bytes(3))                      # a 3-byte IMU frame
    _cansend(9 << codec.NODE_SHIFT | 0x02, f.data)            # another car's frame: ignored, not rejected
    _settle()
    car.poll()
    r = car.rejected
    assert (r["repeated_counter"], r["unknown_id"], r["wrong_length"]) == (1, 1, 1), r
    assert sum(r.values()) == 3, r
    assert car.foreign_frames == 1


def test_bus_off_error_frame_reaches_the_hal(car) -> None:
    """A bus-off error frame (CAN_ERR_FLAG | CAN_ERR_BUSOFF) on the socket raises BusOffError from the read."""
    from base.errors import BusOffError

    _cansend(0x20000000 | 0x040, bytes(8), extended=True)
    with pytest.raises(BusOffError):
        car.read_sensors(timeout_s=5.0)
    h = car.health()
    assert h.bus_off and h.state == "bus_off" and h.error_frames == 1, h


def test_kernel_node_filter_drops_other_cars_frames_but_not_errors(car) -> None:
    """``filter_own_node`` on socketcan is a kernel CAN_RAW_FILTER: other cars' frames never reach the
    socket (not even counted as foreign), this car's bad frames still do (and are counted), and a
    bus-off error frame still reaches the HAL."""
    from hal import codec
    from hal.frames import ImuSample
    from base.errors import BusOffError

    car.filter_own_node()
    assert car.bus.kernel_filtered
    other = codec.encode_imu(ImuSample(9, 0.1, 0.0, 0.0, 9.8), counter=0)
    _cansend(other.arbitration_id, other.data)                  # car 9's IMU frame: not for car 3
    _cansend(3 << codec.NODE_SHIFT | 0x0F, bytes(8))              # car 3, unknown command: passes, rejected
    _settle()
    car.poll()
    assert car.foreign_frames == 0
    assert car.health().rx_frames == 1, car.health()
    assert car.rejected["unknown_id"] == 1, car.rejected
    _cansend(0x20000000 | 0x040, bytes(8), extended=True)
    with pytest.raises(BusOffError):
        car.read_sensors(timeout_s=5.0)


def test_link_down_reaches_the_hal_on_send(car) -> None:
    """``ip link set vcan0 down`` under the HAL's open bus: writing the motor command raises, fast."""
    from hal.frames import MotorCommand
    from base.errors import BusError

    car.write_motor(MotorCommand(3, 0.0, 0.0, False))
    _link("down")
    t = time.monotonic()
    with pytest.raises(BusError):
        car.write_motor(MotorCommand(3, 0.0, 0.0, False))
    assert time.monotonic() - t < 2.0, "sending on a downed link must fail fast, not hang"
    h = car.health()
    assert h.tx_errors == 1 and h.last_error, h


def test_link_down_reaches_the_hal_on_receive(car) -> None:
    """Waiting for sensors while vcan0 goes down: BusError out of read_sensors, not a silent timeout."""
    from base.errors import BusError

    _link("down")
    t = time.monotonic()
    with pytest.raises(BusError):
        car.read_sensors(timeout_s=3.0)
    assert time.monotonic() - t < 2.5, "the HAL waited out its timeout instead of reporting the error"
    assert car.health().rx_errors == 1


def test_candump_capture_of_hal_traffic_decodes_with_cantools(tmp_path: pathlib.Path) -> None:
    """The sitl step's external check, on HAL traffic: candump -L records it, cantools decode -m 0x1f decodes all."""
    import sys

    from hal.bus import open_bus
    from hal.car_io import CarIO, PlantBusIO
    from hal.frames import DriverState, EncoderSample, FirmwareState, ImuSample, MotorCommand, MotorStatus, NodeRole
    from tools.vcan_guest.runner import Runner

    capture = tmp_path / "capture.log"
    with open(capture, "w") as out:
        dump = subprocess.Popen(["candump", "-L", CHANNEL], stdout=out, stderr=subprocess.PIPE)
    time.sleep(0.5)
    assert dump.poll() is None, dump.stderr.read()
    plant_bus = open_bus({"interface": "socketcan", "channel": CHANNEL})
    car_buses = [open_bus({"interface": "socketcan", "channel": CHANNEL}) for _ in (1, 2)]
    try:
        plant = PlantBusIO(plant_bus, [1, 2])
        cars = [CarIO(b, n) for b, n in zip(car_buses, (1, 2))]
        for k in range(5):
            for n in (1, 2):
                plant.send_sensors(n, ImuSample(n, 0.01 * k, 0.0, 0.1, 9.8), EncoderSample(n, 10 * k, -10 * k))
            for car in cars:
                assert car.read_sensors(timeout_s=5.0) is not None
                car.write_motor(MotorCommand(car.node_id, 0.1 * k, -0.1 * k, True))
                car.send_heartbeat(FirmwareState.BALANCING)
            assert len(plant.recv_commands(timeout_s=5.0)) == 2
        plant.send_status(MotorStatus(1, DriverState.ARMED, bus_voltage_v=24.0))
        plant.send_heartbeat(2, NodeRole.IMU, 1, 1234)
        time.sleep(0.3)
    finally:
        for b in (plant_bus, *car_buses):
            b.close()
        dump.send_signal(2)
        dump.wait(timeout=5)
    results = tmp_path / "results"
    results.mkdir()
    runner = Runner(ROOT, sys.executable, results, {"deadline_s": 300})
    try:
        ok, detail, info = runner.decode_capture(capture, ROOT / "hal" / "protocol.dbc")
    finally:
        shutil.rmtree(runner.scratch, ignore_errors=True)
    assert ok, detail
    assert info["frames"] == 5 * (4 + 2 + 2) + 2 and info["undecodable"] == 0 and info["node_ids"] == [1, 2], info
