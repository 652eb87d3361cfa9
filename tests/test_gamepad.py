"""The remote's gamepad mapping (tools.gamepad), driven by input events.

Where ``/dev/uinput`` exists, a virtual gamepad made with ``evdev.UInput`` sends the events and the
remote's own device reader reads them; otherwise (containers) a recorded event sequence is fed
through the same pure :func:`tools.gamepad.map_event` (a stand-in for the device, named so here).
"""
from __future__ import annotations

import os

import pytest

from tools.gamepad import (ABS_Y, BTN_EAST, BTN_NORTH, BTN_SOUTH, BTN_START, EV_ABS, EV_KEY, Axis, map_event,
                           stick_speed)

V_MAX = 1.5
#: A recorded session (type, code, value): stick forward half way, full, back to centre, A (press and
#: release), B, Y, stick full back, START.
RECORDED_EVENTS = [(EV_ABS, ABS_Y, -16384), (EV_ABS, ABS_Y, -32768), (EV_ABS, ABS_Y, 0),
                   (EV_KEY, BTN_SOUTH, 1), (EV_KEY, BTN_SOUTH, 0), (EV_KEY, BTN_EAST, 1), (EV_KEY, BTN_EAST, 0),
                   (EV_KEY, BTN_NORTH, 1), (EV_ABS, ABS_Y, 32767), (EV_KEY, BTN_START, 1)]


def replay(events):
    v, out = 0.0, []
    for t, c, val in events:
        v, cmd, quit_ = map_event(t, c, val, v, V_MAX)
        out.append((round(v, 6), cmd, quit_))
    return out


def test_recorded_events_drive_speed_and_commands_stand_in_for_a_device() -> None:
    got = replay(RECORDED_EVENTS)
    assert 0.6 < got[0][0] < 0.8            # half way forward, past the dead zone
    assert got[1][0] == pytest.approx(V_MAX)
    assert got[2][0] == 0.0                  # centred
    assert got[3][1] == "arm" and got[4][1] is None   # a press, not the release
    assert got[5] == (0.0, "stop", False)    # STOP also zeroes the speed asked
    assert got[7][1] == "kill"
    assert got[8][0] == pytest.approx(-V_MAX, abs=0.02)
    assert got[9][2] is True


def test_dead_zone_and_an_axis_of_another_range() -> None:
    assert stick_speed(-2000, Axis(), V_MAX) == 0.0
    assert stick_speed(0, Axis(0, 255), V_MAX) == pytest.approx(V_MAX)    # 0..255 sticks: 0 is forward
    assert stick_speed(128, Axis(0, 255), V_MAX) == 0.0


@pytest.mark.skipif(not os.path.exists("/dev/uinput"), reason="no /dev/uinput here: the recorded-event test "
                    "stands in for a device")
def test_a_virtual_gamepad_through_evdev() -> None:
    evdev = pytest.importorskip("evdev")
    import select

    from tools.gamepad import axis_of

    caps = {EV_KEY: [BTN_SOUTH, BTN_EAST, BTN_NORTH, BTN_START],
            EV_ABS: [(ABS_Y, evdev.AbsInfo(0, -32768, 32767, 0, 0, 0))]}
    with evdev.UInput(caps, name="dualbeacon-test-pad") as ui:
        dev = evdev.InputDevice(ui.device.path)
        for t, c, val in RECORDED_EVENTS:
            ui.write(t, c, val)
            ui.syn()
        got, v = [], 0.0
        while select.select([dev.fileno()], [], [], 1.0)[0]:
            for ev in dev.read():
                if ev.type in (EV_KEY, EV_ABS):
                    v, cmd, q = map_event(ev.type, ev.code, ev.value, v, V_MAX, axis_of(dev))
                    got.append((round(v, 6), cmd, q))
            if got and got[-1][2]:
                break
        assert got == replay(RECORDED_EVENTS)
