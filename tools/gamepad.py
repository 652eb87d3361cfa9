"""The remote's gamepad, through Linux evdev: the left stick sets the speed, buttons arm, stop and kill.

:func:`map_event` is pure (numeric event codes, no evdev), so recorded events and a real device take
the same path. Mapping (the Linux gamepad API's names):

=================  ==========================================================
input              effect
=================  ==========================================================
``ABS_Y``          speed: stick forward (negative values) = forward, full deflection = ``v_max``;
                   a dead zone of :data:`DEADZONE` around the centre is 0
``BTN_SOUTH`` (A)  ARM
``BTN_EAST`` (B)   STOP
``BTN_NORTH`` (Y)  KILL
``BTN_START``      quit (the fleet is left stopped)
=================  ==========================================================
"""
from __future__ import annotations

from dataclasses import dataclass

EV_KEY, EV_ABS = 1, 3
ABS_Y = 1
BTN_SOUTH, BTN_EAST, BTN_NORTH, BTN_START = 304, 305, 307, 315
BUTTONS = {BTN_SOUTH: "arm", BTN_EAST: "stop", BTN_NORTH: "kill"}
#: Fraction of the stick's half-range read as centred.
DEADZONE = 0.1
#: Speed resolution [m/s]: the reference changes only in steps of this (no flood of updates).
SPEED_QUANTUM_M_S = 0.02


@dataclass(frozen=True)
class Axis:
    """An absolute axis's range (``evdev.AbsInfo``'s min and max)."""

    min: int = -32768
    max: int = 32767


def stick_speed(value: int, axis: Axis, v_max_m_s: float) -> float:
    """Speed [m/s] for a stick position: forward (below centre) positive, dead zone 0, quantised."""
    mid, half = 0.5 * (axis.max + axis.min), 0.5 * (axis.max - axis.min)
    f = -(value - mid) / half if half > 0 else 0.0
    f = max(-1.0, min(1.0, f))
    if abs(f) < DEADZONE:
        return 0.0
    f = (abs(f) - DEADZONE) / (1.0 - DEADZONE) * (1 if f > 0 else -1)
    return round(f * v_max_m_s / SPEED_QUANTUM_M_S) * SPEED_QUANTUM_M_S


def map_event(ev_type: int, code: int, value: int, v_m_s: float, v_max_m_s: float,
              axis: Axis = Axis()) -> tuple[float, str | None, bool]:
    """One input event: (new speed [m/s], command ``arm``/``stop``/``kill`` or None, quit?).

    A button acts on its press (value 1), not on its release or auto-repeat.
    """
    if ev_type == EV_ABS and code == ABS_Y:
        return stick_speed(value, axis, v_max_m_s), None, False
    if ev_type == EV_KEY and value == 1:
        if code == BTN_START:
            return v_m_s, None, True
        if code in BUTTONS:
            return (0.0 if code != BTN_SOUTH else v_m_s), BUTTONS[code], False
    return v_m_s, None, False


def open_device(path: str | None):  # -> evdev.InputDevice
    """The gamepad (``path``, or the first device with an ABS_Y axis and BTN_SOUTH).

    Raises
    ------
    ConfigError
        evdev is not installed, or no such device.
    """
    from base.errors import ConfigError

    try:
        import evdev
    except ImportError:
        raise ConfigError("command line", "--gamepad", "the evdev package (pip install 'dualbeacon[desktop]')",
                          "evdev not installed") from None
    paths = [path] if path else evdev.list_devices()
    for p in paths:
        try:
            dev = evdev.InputDevice(p)
        except OSError as exc:
            if path:
                raise ConfigError("command line", "--gamepad-device", "a readable input device", exc.strerror) from None
            continue
        caps = dev.capabilities()
        if ABS_Y in [c[0] if isinstance(c, tuple) else c for c in caps.get(EV_ABS, [])] and \
                BTN_SOUTH in caps.get(EV_KEY, []):
            return dev
    raise ConfigError("command line", "--gamepad-device", "a gamepad (an ABS_Y axis and BTN_SOUTH)",
                      path or "none found in /dev/input")


def axis_of(dev) -> Axis:
    """The device's ABS_Y range."""
    info = dev.absinfo(ABS_Y)
    return Axis(info.min, info.max)
