"""The real-time SITL tests excuse a failure only when the recording shows a stall (tests/sitl_helpers.py).

A synthetic recording, written by the real recorder into a real MCAP: the plant's IMU frames of car 1
every 5 ms and the MotorCommand frames of cars 1 and 2, with one pause put in on purpose.
"""
from __future__ import annotations

import pathlib

import pytest

from hal import codec
from hal.frames import ImuSample, MotorCommand
from tests.sitl_helpers import STALL_S, longest_pause, xfail_if_the_machine_stalled
from tools.mcaplog import AsyncMcapLog
from tools.recorder import Recorder

T0 = 1_765_600_000.0


def recording(tmp_path: pathlib.Path, pause: tuple[str, int, float]) -> pathlib.Path:
    """3 s at 200 Hz; ``pause`` = (kind, node, seconds): that stream misses frames from 1.5 s on."""
    kind, node, gap_s = pause
    path = tmp_path / f"{kind}-{node}.mcap"
    log = AsyncMcapLog(path)
    rec = Recorder(log, robots={1: "A", 2: "B"})
    for k in range(600):
        t = T0 + 0.005 * k
        streams = [("imu", 1, codec.encode_imu(ImuSample(1, 0.0, 0.0, 0.0, 9.81), k % 16))]
        streams += [("cmd", n, codec.encode_motor_command(MotorCommand(n, 0.0, 0.0, True), k % 16)) for n in (1, 2)]
        for name, n, frame in streams:
            if (name, n) == (kind, node) and 300 <= k < 300 + round(gap_s / 0.005):
                continue
            frame.timestamp_s, frame.channel = t, "vcan0"
            rec.on_can_frame(frame)
    rec.finish()
    log.close()
    return path


@pytest.mark.parametrize("kind, node, what", [("imu", 1, "the plant's IMU frames of node 1"),
                                              ("cmd", 2, "firmware (node 2)'s commands")])
def test_longest_pause_finds_the_pause_and_who_paused(tmp_path, kind, node, what) -> None:
    gap, who = longest_pause([recording(tmp_path, (kind, node, 0.040))])
    assert gap == pytest.approx(0.045, abs=1e-6)     # 40 ms missing = a 45 ms interval
    assert who.startswith(what) and "ending 1.54 s in" in who, who


def test_a_failure_with_a_stall_xfails_and_says_so(tmp_path) -> None:
    mcap = recording(tmp_path, ("imu", 1, 0.040))
    with pytest.raises(pytest.xfail.Exception, match=r"IMU frames of node 1 .* paused 45 ms.*the check said: x"):
        with xfail_if_the_machine_stalled(mcap):
            assert False, "x"


def test_a_failure_without_a_stall_fails(tmp_path) -> None:
    mcap = recording(tmp_path, ("imu", 1, 0.005))    # one frame late: 10 ms, under the 15 ms of 3 periods
    assert longest_pause([mcap])[0] < STALL_S
    with pytest.raises(AssertionError, match="a real regression"):
        with xfail_if_the_machine_stalled(mcap):
            assert False, "a real regression"


def test_the_firmware_stopped_on_purpose_does_not_excuse(tmp_path) -> None:
    mcap = recording(tmp_path, ("cmd", 2, 2.0))      # B killed by the test
    with pytest.raises(AssertionError):
        with xfail_if_the_machine_stalled(mcap, skip_commands_of=(2,)):
            assert False
    with xfail_if_the_machine_stalled(mcap, skip_commands_of=(2,)):
        pass                                           # and a passing check passes
