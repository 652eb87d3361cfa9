"""Comparing re-simulated motor commands with the logged ones (pure).

For a lockstep log they must be the same bytes (CRC and rolling counter included); for a real-time
log the timer decided which beacons each step used, so only statistics are meaningful.
"""
from __future__ import annotations

import bisect
import math
from dataclasses import dataclass
from typing import Any, Sequence

from base.errors import FrameRejected
from hal import codec
from hal.frames import Frame, MotorCommand


@dataclass(frozen=True)
class CommandValue:
    """A motor command frame as bytes and decoded values."""

    data_hex: str
    torque_left_nm: float | None
    torque_right_nm: float | None
    enable: bool | None
    counter: int | None
    error: str | None = None      #: why it did not decode (e.g. ``bad_crc``)

    @classmethod
    def of(cls, frame: Frame) -> "CommandValue":
        data = bytes(frame.data)
        try:
            msg = codec.decode(frame)
        except FrameRejected as exc:
            return cls(data.hex(), None, None, None, data[1] & 0xF if len(data) > 1 else None, exc.reason)
        assert isinstance(msg, MotorCommand)
        return cls(data.hex(), msg.torque_left_nm, msg.torque_right_nm, msg.enable, codec.frame_counter(frame))

    def max_dtorque_nm(self, other: "CommandValue") -> float | None:
        """The larger wheel's torque difference to ``other``, N·m; None when either did not decode."""
        if (self.torque_left_nm is None or self.torque_right_nm is None or other.torque_left_nm is None
                or other.torque_right_nm is None):
            return None
        return max(abs(self.torque_left_nm - other.torque_left_nm), abs(self.torque_right_nm - other.torque_right_nm))

    def values(self) -> tuple[Any, Any, Any]:
        return self.torque_left_nm, self.torque_right_nm, self.enable

    def text(self) -> str:
        if self.error:
            return f"[{self.data_hex}] ({self.error})"
        return (f"L {self.torque_left_nm:+.4f} N·m, R {self.torque_right_nm:+.4f} N·m, "
                f"enable {int(bool(self.enable))}, counter {self.counter} [{self.data_hex}]")


@dataclass(frozen=True)
class Mismatch:
    """The first command that differs."""

    step: int                      #: control step k (0 = first), also the command's index
    t_s: float                     #: control time k / control_hz, s
    log_time_ns: int | None        #: when the logged command was recorded, ns
    logged: CommandValue | None    #: None: the log has no command there
    resim: CommandValue | None     #: None: the re-simulation made no command there
    bytes_differ: bool
    values_differ: bool



def compare_commands(logged: Sequence[tuple[Frame, int, int]], resim: Sequence[tuple[Frame, int]],
                     dt_s: float, lockstep: bool) -> dict[str, Any]:
    """Compare logged and re-simulated motor command frames of one car.

    Parameters
    ----------
    logged : sequence of (Frame, int, int)
        Logged commands: frame, log position (index among raw frames), log time ns.
    resim : sequence of (Frame, int)
        Re-simulated commands: frame, log position of the last frame read before it.
    dt_s : float
        Control period, s (for the mismatch's time).
    lockstep : bool
        Pair by index (lockstep: command k with command k). Otherwise pair each
        re-simulated command with the first logged one after its sensor frames.

    Returns
    -------
    dict
        ``compared``, ``identical_bytes``, ``identical_values``, ``first_mismatch``
        (:class:`Mismatch` or None), ``max_abs_dtorque_nm``, ``mean_abs_dtorque_nm``, ``enable_differs``,
        ``logged_enabled`` (logged commands with enable set).
    """
    pairs: list[tuple[int, int | None]] = []   # (resim index, logged index)
    if lockstep:
        pairs = [(i, i if i < len(logged) else None) for i in range(len(resim))]
    else:
        pos = [p for _, p, _ in logged]
        for i, (_, p) in enumerate(resim):
            after = bisect.bisect_right(pos, p)
            pairs.append((i, after if after < len(logged) else None))
    compared = same_bytes = same_values = enable_diff = 0
    enabled = sum(1 for f, _, _ in logged if CommandValue.of(f).enable)
    first: Mismatch | None = None
    dts: list[float] = []
    for i, j in pairs:
        r = CommandValue.of(resim[i][0])
        if j is None:
            if first is None and lockstep:
                first = Mismatch(i, i * dt_s, None, None, r, True, True)
            continue
        lf, _, t_ns = logged[j]
        lv = CommandValue.of(lf)
        compared += 1
        b_same = bytes(lf.data) == bytes(resim[i][0].data)
        v_same = lv.error is None and lv.values() == r.values()
        same_bytes += b_same
        same_values += v_same
        dt = lv.max_dtorque_nm(r)
        if dt is not None:
            dts.append(dt)
            enable_diff += lv.enable != r.enable
        if first is None and not (b_same and v_same):
            first = Mismatch(i, i * dt_s, t_ns, lv, r, not b_same, not v_same)
    if lockstep and first is None and len(logged) > len(resim):
        k = len(resim)
        first = Mismatch(k, k * dt_s, logged[k][2], CommandValue.of(logged[k][0]), None, True, True)
    return {"compared": compared, "identical_bytes": same_bytes, "identical_values": same_values,
            "first_mismatch": first, "max_abs_dtorque_nm": max(dts) if dts else 0.0,
            "mean_abs_dtorque_nm": math.fsum(dts) / len(dts) if dts else 0.0, "enable_differs": enable_diff,
            "logged_enabled": enabled}
