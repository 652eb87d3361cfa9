"""Vectorised DBC quantisation for the in-process simulator.

``dualbeacon sim`` does not put frames on a bus, but its sensor and motor
values must be exactly what a bus would deliver. These functions give,
element-wise and bit-for-bit, what :mod:`hal.codec` encode -> decode (and so
cantools' ``encode_message`` -> ``decode_message``) gives: the same clipping to
the DBC range, the same round-half-to-even of ``(value - offset) / scale``,
the same ``raw * scale + offset`` back, the same 24-bit wrap of encoder
counts. All scales and ranges come from the DBC through :mod:`hal.dbc`.

NaN is rejected with :class:`base.errors.ProtocolError`, as the encoder does.
"""
from __future__ import annotations

import numba
import numpy as np
from numpy.typing import ArrayLike, NDArray

from hal.dbc import ENCODERS, IMU, MOTOR_COMMAND, SignalInfo, signal_info
from base.errors import ProtocolError


@numba.njit(cache=True)
def _quantise_kernel(x: np.ndarray, lo: float, hi: float, offset: float, scale: float) -> tuple[np.ndarray, bool]:
    """Clip, round half to even (np.rint, as np.round and cantools), scale back; flags NaN."""
    out = np.empty_like(x)
    bad = False
    for i in range(x.shape[0]):
        v = x[i]
        if v != v:
            bad = True
            v = 0.0
        v = min(max(v, lo), hi)
        out[i] = np.rint((v - offset) / scale) * scale + offset
    return out, bad


def _quantise(values: ArrayLike, sig: SignalInfo) -> NDArray[np.float64]:
    if type(values) is np.ndarray and values.dtype == np.float64 and values.ndim == 1 and \
            values.flags.c_contiguous:   # the simulator's own arrays: straight to the kernel
        out, bad = _quantise_kernel(values, sig.minimum, sig.maximum, sig.offset, sig.scale)
    else:
        x = np.asarray(values, dtype=np.float64)
        out, bad = _quantise_kernel(np.ascontiguousarray(x.ravel()), sig.minimum, sig.maximum, sig.offset,
                                    sig.scale)
        out = out.reshape(x.shape)
    if bad:
        raise ProtocolError(f"{sig.name}: NaN cannot be encoded")
    return out


_GP = signal_info(IMU, "gyro_pitch_rad_s")
_GY = signal_info(IMU, "gyro_yaw_rad_s")
_AX = signal_info(IMU, "accel_x_m_s2")
_AZ = signal_info(IMU, "accel_z_m_s2")
_TL = signal_info(MOTOR_COMMAND, "torque_left_nm")
_TR = signal_info(MOTOR_COMMAND, "torque_right_nm")
_ENC = signal_info(ENCODERS, "left_counts")
_ENC_HALF = 1 << (_ENC.length - 1)
_ENC_MOD = 1 << _ENC.length


def quantise_imu(gyro_pitch_rad_s: ArrayLike, gyro_yaw_rad_s: ArrayLike, accel_x_m_s2: ArrayLike,
                 accel_z_m_s2: ArrayLike) -> tuple[NDArray[np.float64], ...]:
    """Quantise IMU values as the ``Imu`` frame does.

    Parameters
    ----------
    gyro_pitch_rad_s, gyro_yaw_rad_s : array_like
        Body rates, rad/s (clipped to [-8.192, 8.19], 0.002 rad/s steps).
    accel_x_m_s2, accel_z_m_s2 : array_like
        Specific force, m/s² (clipped to [-20.48, 20.475], 0.005 m/s² steps).

    Returns
    -------
    tuple of ndarray
        ``(gyro_pitch_rad_s, gyro_yaw_rad_s, accel_x_m_s2, accel_z_m_s2)``, float64.

    Raises
    ------
    ProtocolError
        Any NaN input.
    """
    return (_quantise(gyro_pitch_rad_s, _GP), _quantise(gyro_yaw_rad_s, _GY),
            _quantise(accel_x_m_s2, _AX), _quantise(accel_z_m_s2, _AZ))


def quantise_motor_command(torque_left_nm: ArrayLike, torque_right_nm: ArrayLike
                           ) -> tuple[NDArray[np.float64], NDArray[np.float64]]:
    """Quantise wheel torques as the ``MotorCommand`` frame does.

    Parameters
    ----------
    torque_left_nm, torque_right_nm : array_like
        Torques, N·m (clipped to [-16, 16], 0.0005 N·m steps).

    Returns
    -------
    tuple of ndarray
        ``(torque_left_nm, torque_right_nm)``, float64.

    Raises
    ------
    ProtocolError
        Any NaN input.
    """
    return _quantise(torque_left_nm, _TL), _quantise(torque_right_nm, _TR)


def wrap_encoder_counts(counts: ArrayLike) -> NDArray[np.int64]:
    """Wrap encoder counts into the 24-bit signed wire range, as the ``Encoders`` frame does.

    Non-integer input is rounded half-to-even first (as the encoder does).

    Parameters
    ----------
    counts : array_like
        Counts, any integer (or finite float) values.

    Returns
    -------
    ndarray of int64
        Counts in ``[-2**23, 2**23 - 1]``.

    Raises
    ------
    ProtocolError
        NaN or infinite input.
    """
    c = np.asarray(counts)
    if c.dtype.kind == "f":
        if not np.isfinite(c).all():
            raise ProtocolError("encoder counts: NaN or infinity cannot be encoded")
        c = np.round(c)
    c = c.astype(np.int64)
    return (c + _ENC_HALF) % _ENC_MOD - _ENC_HALF


def unwrap_encoder_counts(previous_unwrapped: ArrayLike, wrapped: ArrayLike) -> NDArray[np.int64]:
    """Unwrap received counts with modular deltas (vectorised :func:`hal.codec.unwrap_counts`).

    Parameters
    ----------
    previous_unwrapped : array_like of int
        Last unwrapped counts, counts.
    wrapped : array_like of int
        New wire (wrapped) counts, counts.

    Returns
    -------
    ndarray of int64
        New unwrapped counts (exact while the wheel moves < 2**23 counts per frame).
    """
    prev = np.asarray(previous_unwrapped, dtype=np.int64)
    w = np.asarray(wrapped, dtype=np.int64)
    return prev + ((w - prev + _ENC_HALF) % _ENC_MOD - _ENC_HALF)
