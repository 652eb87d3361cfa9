"""``dualbeacon car test-motors``: each wheel's encoder and motor, with the wheels off the ground
(ODrive's and moteus's motor and encoder check before closed loop).

1. The user turns each wheel one full turn forward by hand (a mark on the tyre): that wheel's
   encoder must count up by the car file's ``counts_per_rev`` (within 5 %), and the other not at all.
2. A small torque pulse on each side: that wheel must turn forward (its encoder's sign known from
   step 1), the other not.
3. Commands stop: the driver's watchdog must zero the torque within 50 ms.

Each wrong result says what to swap.
"""
from __future__ import annotations

import time
from dataclasses import dataclass
from typing import Callable

import numpy as np

from base.car import CarModel
from hal.frames import DriverState, MotorCommand
from tools.car.link import CarLink

SIDES = ("left", "right")
CPR_TOLERANCE = 0.05
#: The pulse: this fraction of the torque limit, for this long.
PULSE_FRACTION, PULSE_S = 0.1, 0.3
#: A wheel "turned" past this many counts; the other may creep this much.
MOVED_COUNTS, STILL_FRACTION = 50, 0.1
WATCHDOG_LIMIT_S = 0.050


@dataclass
class Line:
    """One result line: ok, its name, what was seen (and what to do)."""

    ok: bool
    name: str
    text: str

    def __str__(self) -> str:
        return f"{'PASS' if self.ok else 'FAIL'}  {self.name:<22} {self.text}"


def counts_now(link: CarLink) -> np.ndarray:
    """The newest unwrapped counts (left, right), after what has queued."""
    link.io.poll()
    return link.read(3 * link.period_s).enc[-1].copy()


def hand_turns(link: CarLink, car: CarModel, ask: Callable[[str], None]) -> tuple[list[Line], list[int]]:
    """Step 1: each wheel turned by hand. Returns the lines and each encoder's sign (0: unknown)."""
    lines, signs = [], []
    for i, side in enumerate(SIDES):
        c0 = counts_now(link)
        ask(f"Turn the {side.upper()} wheel one full turn FORWARD by hand (a mark on the tyre), then press Enter")
        d = counts_now(link) - c0
        own, other = int(d[i]), int(d[1 - i])
        if abs(own) < MOVED_COUNTS and abs(other) >= MOVED_COUNTS:
            lines.append(Line(False, f"encoder {side}", f"the {SIDES[1 - i]} encoder counted ({other}) when the "
                              f"{side} wheel turned: swap the encoder connectors (left <-> right)"))
            signs.append(0)
            continue
        if abs(own) < MOVED_COUNTS:
            lines.append(Line(False, f"encoder {side}", f"no counts ({own}) for a turn: the encoder is stuck or "
                              "unplugged (check its supply and A/B lines)"))
            signs.append(0)
            continue
        sign = 1 if own > 0 else -1
        signs.append(sign)
        ratio = abs(own) / car.counts_per_rev
        if sign < 0:
            lines.append(Line(False, f"encoder {side}", f"counts down ({own}) for a forward turn: swap the {side} "
                              "encoder's A and B lines (or invert it in the encoder node)"))
        elif abs(ratio - 1.0) > CPR_TOLERANCE:
            lines.append(Line(False, f"encoder {side}", f"{abs(own)} counts for a turn, the car file says "
                              f"{car.counts_per_rev} (encoder.counts_per_rev): fix the file or the node's resolution"))
        else:
            lines.append(Line(True, f"encoder {side}", f"{own} counts for a turn (car file {car.counts_per_rev})"))
    return lines, signs


def pulses(link: CarLink, car: CarModel, signs: list[int]) -> list[Line]:
    """Step 2: a torque pulse on each side in turn."""
    lines = []
    tau = PULSE_FRACTION * car.torque_max_nm
    node = link.entry.node_id
    for i, side in enumerate(SIDES):
        link.disarm()
        c0 = counts_now(link)
        cmd = MotorCommand(node, tau if i == 0 else 0.0, tau if i == 1 else 0.0, True)
        link.read(PULSE_S, cmd)
        link.read(0.05, MotorCommand(node, 0.0, 0.0, False))
        time.sleep(0.3)                     # let the wheel run down before the next
        d = counts_now(link) - c0
        own, other = int(d[i]), int(d[1 - i])
        if abs(own) < MOVED_COUNTS and abs(other) >= MOVED_COUNTS:
            lines.append(Line(False, f"motor {side}", f"the {SIDES[1 - i]} wheel turned for a {side} command: "
                              "swap the motor connectors (left <-> right) or the driver's channels"))
        elif abs(own) < MOVED_COUNTS:
            lines.append(Line(False, f"motor {side}", f"the wheel did not turn ({own} counts) for {tau:.3f} N m: "
                              "is the driver powered, its motor connected, the wheel free?"))
        elif signs[i] == 0:
            lines.append(Line(False, f"motor {side}", f"turned ({own} counts) but its encoder's sign is unknown"))
        elif own * signs[i] < 0:
            lines.append(Line(False, f"motor {side}", f"turns BACKWARDS for a forward command: swap the {side} "
                              "motor's leads (or set the driver's direction for that channel)"))
        else:
            lines.append(Line(True, f"motor {side}", f"forward for a forward command ({own} counts in {PULSE_S} s)"))
        if abs(other) > STILL_FRACTION * abs(own) and abs(other) >= MOVED_COUNTS and abs(own) >= MOVED_COUNTS:
            lines.append(Line(False, f"motor {side}", f"the other wheel turned too ({other} counts): "
                              "are the channels wired in parallel?"))
    return lines


def watchdog(link: CarLink, car: CarModel) -> Line:
    """Step 3: commands stop; the driver must zero its torque within 50 ms (its status says when)."""
    node = link.entry.node_id
    tau = 0.5 * PULSE_FRACTION * car.torque_max_nm
    link.disarm()
    link.read(0.2, MotorCommand(node, tau, tau, True))
    t_last = time.monotonic()
    link.traffic.status.clear()
    link.listen(0.3)
    zero = [t for t, st in link.traffic.status if t > t_last and st.state != DriverState.ARMED
            and st.torque_left_measured_nm == 0.0 and st.torque_right_measured_nm == 0.0]
    period = np.diff([t for t, _ in link.traffic.status]).mean() if len(link.traffic.status) > 2 else 0.02
    link.disarm()
    if not link.traffic.status:
        return Line(False, "watchdog", "no status from the motor driver: is it on the bus?")
    if not zero:
        return Line(False, "watchdog", "the driver kept its torque 300 ms after the commands stopped: enable its "
                    "command watchdog (50 ms) in the driver's firmware; NOT SAFE to balance")
    dt = zero[0] - t_last
    # the status comes at its own rate: the trip happened at most one status period before it was seen
    ok = dt - period <= WATCHDOG_LIMIT_S + 0.01
    return Line(ok, "watchdog", f"torque zero {dt * 1000:.0f} ms after the last command (status every "
                f"{period * 1000:.0f} ms; limit {WATCHDOG_LIMIT_S * 1000:.0f} ms)")
