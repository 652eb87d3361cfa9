"""SocketCAN error frames (``<linux/can/error.h>``): their classes, what they say, and how to build one.

An error frame carries its error class bits in the arbitration id and details in the data
(``data[1]``: controller state, ``data[6:8]``: TEC and REC). :func:`read_error_frame` turns one into
what it means for a bus's health; :class:`hal.bus.CanBus` applies that.
"""
from __future__ import annotations

from dataclasses import dataclass

from hal.frames import Frame

# Error classes (in the error frame's id).
CAN_ERR_TX_TIMEOUT = 0x001
CAN_ERR_LOSTARB = 0x002
CAN_ERR_CRTL = 0x004
CAN_ERR_PROT = 0x008
CAN_ERR_TRX = 0x010
CAN_ERR_ACK = 0x020
CAN_ERR_BUSOFF = 0x040
CAN_ERR_BUSERROR = 0x080
CAN_ERR_RESTARTED = 0x100
CAN_ERR_CNT = 0x200
_ERR_NAMES = ((CAN_ERR_TX_TIMEOUT, "tx-timeout"), (CAN_ERR_LOSTARB, "lost-arbitration"),
              (CAN_ERR_CRTL, "controller"), (CAN_ERR_PROT, "protocol-violation"),
              (CAN_ERR_TRX, "transceiver"), (CAN_ERR_ACK, "no-ack"), (CAN_ERR_BUSOFF, "bus-off"),
              (CAN_ERR_BUSERROR, "bus-error"), (CAN_ERR_RESTARTED, "restarted"),
              (CAN_ERR_CNT, "error-counters"))
# Controller details (data[1] of a CAN_ERR_CRTL frame).
CAN_ERR_CRTL_RX_WARNING = 0x04
CAN_ERR_CRTL_TX_WARNING = 0x08
CAN_ERR_CRTL_RX_PASSIVE = 0x10
CAN_ERR_CRTL_TX_PASSIVE = 0x20
CAN_ERR_CRTL_ACTIVE = 0x40


@dataclass(frozen=True, slots=True)
class ErrorReport:
    """What one error frame says about the bus.

    Attributes
    ----------
    text : str
        Human-readable summary (:func:`describe_error_frame`).
    state : str or None
        The controller state it reports (``active``, ``warning``, ``passive``, ``bus_off``); None: unchanged.
    bus_off : bool or None
        True: went bus-off; False: restarted; None: unchanged.
    counters : (int, int) or None
        The controller's (TEC, REC), when the frame carries them.
    """

    text: str
    state: str | None
    bus_off: bool | None
    counters: tuple[int, int] | None


def describe_error_frame(error_class: int, data: bytes) -> str:
    """Human-readable summary of a SocketCAN error frame (class bits and controller details)."""
    names = [n for bit, n in _ERR_NAMES if error_class & bit] or [f"class 0x{error_class:x}"]
    text = ",".join(names)
    if error_class & CAN_ERR_CRTL and len(data) > 1 and data[1]:
        text += f" (controller 0x{data[1]:02x})"
    return text


def read_error_frame(error_class: int, data: bytes) -> ErrorReport:
    """What an error frame of class ``error_class`` with ``data`` reports (bus-off wins over a restart)."""
    state: str | None = None
    bus_off: bool | None = None
    counters = (data[6], data[7]) if error_class & CAN_ERR_CNT and len(data) >= 8 else None
    if error_class & CAN_ERR_CRTL and len(data) > 1:
        d = data[1]
        if d & (CAN_ERR_CRTL_RX_PASSIVE | CAN_ERR_CRTL_TX_PASSIVE):
            state = "passive"
        elif d & (CAN_ERR_CRTL_RX_WARNING | CAN_ERR_CRTL_TX_WARNING):
            state = "warning"
        elif d & CAN_ERR_CRTL_ACTIVE:
            state = "active"
    if error_class & CAN_ERR_RESTARTED:
        state, bus_off = "active", False
    if error_class & CAN_ERR_BUSOFF:
        state, bus_off = "bus_off", True
    return ErrorReport(describe_error_frame(error_class, data), state, bus_off, counters)


def error_frame(error_class: int, data: bytes = bytes(8)) -> Frame:
    """Build an error frame (e.g. to inject a bus-off on a virtual bus in a test)."""
    return Frame(error_class, bytes(data), is_error_frame=True, is_extended_id=True)
