"""The CAN frame type and the typed messages of the dualbeacon protocol.

:class:`Frame` is the only frame type outside :mod:`hal.bus` (which alone
converts it to and from ``can.Message``). The message dataclasses carry
physical values with their unit in every field name; :mod:`hal.codec` turns
them into frames and back through the scaled integers of ``hal/protocol.dbc``.

The enums here mirror the DBC's ``VAL_`` tables and fault bits;
:mod:`hal.dbc` checks at import that they agree with the DBC, so a change
to one without the other fails loudly.
"""
from __future__ import annotations

import enum
from dataclasses import dataclass

#: The highest arbitration id of a classic CAN frame, by ``is_extended_id`` (11 or 29 bits).
MAX_ARBITRATION_ID = {False: 0x7FF, True: 0x1FFFFFFF}
#: The most data bytes a classic CAN frame carries.
MAX_CLASSIC_DATA = 8


@dataclass(slots=True)
class Frame:
    """One classic CAN frame, independent of python-can.

    Parameters
    ----------
    arbitration_id : int
        11-bit (or 29-bit when ``is_extended_id``) identifier. In this
        protocol ``node_id << 5 | command``.
    data : bytes
        Payload, 0..8 bytes.
    timestamp_s : float
        Receive timestamp from the interface, s (epoch based for python-can's
        virtual, udp_multicast and socketcan interfaces); 0.0 for frames
        built locally and not yet sent.
    is_extended_id : bool
        29-bit identifier. This protocol only uses 11-bit ids.
    is_error_frame : bool
        An error frame (SocketCAN error class in ``arbitration_id``).
    is_remote_frame : bool
        A remote transmission request.
    dlc : int or None
        Data length code; None means ``len(data)``.
    channel : str or None
        The bus channel it was received on.
    """

    arbitration_id: int
    data: bytes
    timestamp_s: float = 0.0
    is_extended_id: bool = False
    is_error_frame: bool = False
    is_remote_frame: bool = False
    dlc: int | None = None
    channel: str | None = None

    @property
    def length(self) -> int:
        """Declared length in bytes (``dlc``, or ``len(data)`` when unset)."""
        return len(self.data) if self.dlc is None else self.dlc


class DriverState(enum.IntEnum):
    """Motor driver state (``MotorStatus.state``, ``HeartbeatDriver.state``)."""

    IDLE = 0
    ARMED = 1
    WATCHDOG_TRIPPED = 2
    FAULT = 3


class FirmwareState(enum.IntEnum):
    """Firmware safety state (``HeartbeatFirmware.state``)."""

    STANDBY = 0
    BALANCING = 1
    FAULT = 2


class SensorNodeState(enum.IntEnum):
    """IMU / encoder node state (``HeartbeatImu.state``, ``HeartbeatEncoders.state``)."""

    INIT = 0
    OK = 1
    FAULT = 2


class NodeRole(enum.IntEnum):
    """The kind of node that sends a heartbeat (one heartbeat command per kind)."""

    FIRMWARE = 0
    MOTOR_DRIVER = 1
    IMU = 2
    ENCODERS = 3


class FaultFlags(enum.IntFlag):
    """Motor driver fault bits (``MotorStatus`` byte 1, bit i = signal ``fault_<name>``)."""

    NONE = 0
    WATCHDOG = 1 << 0
    OVERCURRENT = 1 << 1
    UNDERVOLTAGE = 1 << 2
    OVERTEMPERATURE = 1 << 3
    COMMAND_INVALID = 1 << 4
    ENCODER = 1 << 5


@dataclass(slots=True)
class MotorCommand:
    """Wheel torque command, firmware to motor driver.

    Parameters
    ----------
    node_id : int
        The car's node id, 1..63.
    torque_left_nm, torque_right_nm : float
        Wheel torques, N·m (0.0005 N·m/bit, clipped to ±16 N·m on encode).
    enable : bool
        Driver output enabled; False commands zero torque.
    """

    node_id: int
    torque_left_nm: float
    torque_right_nm: float
    enable: bool


@dataclass(slots=True)
class ImuSample:
    """IMU sample, IMU node to firmware.

    Parameters
    ----------
    node_id : int
        The car's node id, 1..63.
    gyro_pitch_rad_s, gyro_yaw_rad_s : float
        Body rates, rad/s (0.002 rad/s/bit, ±8.19 rad/s).
    accel_x_m_s2, accel_z_m_s2 : float
        Specific force, m/s² (0.005 m/s²/bit, ±20.48 m/s²).
    """

    node_id: int
    gyro_pitch_rad_s: float
    gyro_yaw_rad_s: float
    accel_x_m_s2: float
    accel_z_m_s2: float


@dataclass(slots=True)
class EncoderSample:
    """Wheel encoder counts, encoder node to firmware.

    Parameters
    ----------
    node_id : int
        The car's node id, 1..63.
    left_counts, right_counts : int
        Counts, wrapped to 24-bit signed (-2**23 .. 2**23-1) on the wire;
        unwrap with :func:`hal.codec.unwrap_counts`.
    """

    node_id: int
    left_counts: int
    right_counts: int


@dataclass(slots=True)
class MotorStatus:
    """Motor driver status, driver to firmware.

    Parameters
    ----------
    node_id : int
        The car's node id, 1..63.
    state : DriverState
        Driver state.
    fault_flags : FaultFlags
        Active faults.
    torque_left_measured_nm, torque_right_measured_nm : float
        Torque the driver applies, N·m (0.0005 N·m/bit).
    bus_voltage_v : float
        DC bus voltage, V (0.01 V/bit).
    """

    node_id: int
    state: DriverState
    fault_flags: FaultFlags = FaultFlags.NONE
    torque_left_measured_nm: float = 0.0
    torque_right_measured_nm: float = 0.0
    bus_voltage_v: float = 0.0


@dataclass(slots=True)
class Heartbeat:
    """Heartbeat, sent at 10 Hz by every node.

    Parameters
    ----------
    node_id : int
        The car's node id, 1..63.
    role : NodeRole
        Which node of the car sends it.
    state : int
        The node's state: :class:`FirmwareState`, :class:`DriverState` or
        :class:`SensorNodeState` by role (decoded as that enum).
    uptime_ms : int
        Time since the node started, ms (wraps at 2**32).
    protocol_version : int
        The DBC ``VERSION`` the sender speaks (filled in by the encoder).
    """

    node_id: int
    role: NodeRole
    state: int
    uptime_ms: int
    protocol_version: int = 0


Message = MotorCommand | ImuSample | EncoderSample | MotorStatus | Heartbeat
"""Any decoded protocol message."""

STATE_ENUM_BY_ROLE: dict[NodeRole, type[enum.IntEnum]] = {
    NodeRole.FIRMWARE: FirmwareState,
    NodeRole.MOTOR_DRIVER: DriverState,
    NodeRole.IMU: SensorNodeState,
    NodeRole.ENCODERS: SensorNodeState,
}
