"""Helpers for the tests that step the control core."""
from __future__ import annotations

from firmware_py import core
from firmware_py.observers import Neighbours, RefInput


def one_car_inputs(inp: core.CoreInputs, i: int) -> core.CoreInputs:
    """Car ``i``'s inputs out of N cars' (each array sliced to that one car)."""
    sl = slice(i, i + 1)
    return core.CoreInputs(inp.gyro_pitch_rad_s[sl], inp.gyro_yaw_rad_s[sl], inp.accel_x_m_s2[sl],
                           inp.accel_z_m_s2[sl], inp.enc_counts[sl], inp.sensors_valid[sl],
                           Neighbours(inp.neighbours.x_m[sl], inp.neighbours.v_m_s[sl],
                                      inp.neighbours.offset_m[sl], inp.neighbours.weight[sl]),
                           RefInput(inp.reference.x_m[sl], inp.reference.v_m_s[sl], inp.reference.weight[sl]),
                           inp.bus_off[sl], inp.driver_fault[sl], inp.arm[sl], inp.disarm[sl])
