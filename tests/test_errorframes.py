"""hal.errorframes: what a SocketCAN error frame says about the bus (the bus suite checks it through a bus)."""
from __future__ import annotations

from hal.errorframes import (
    CAN_ERR_BUSOFF,
    CAN_ERR_CNT,
    CAN_ERR_CRTL,
    CAN_ERR_CRTL_ACTIVE,
    CAN_ERR_CRTL_RX_WARNING,
    CAN_ERR_CRTL_TX_PASSIVE,
    CAN_ERR_PROT,
    CAN_ERR_RESTARTED,
    error_frame,
    read_error_frame,
)


def test_controller_states_and_counters() -> None:
    warn = read_error_frame(CAN_ERR_CRTL | CAN_ERR_CNT, bytes([0, CAN_ERR_CRTL_RX_WARNING, 0, 0, 0, 0, 96, 97]))
    assert (warn.state, warn.bus_off, warn.counters) == ("warning", None, (96, 97))
    assert warn.text == "controller,error-counters (controller 0x04)"
    passive = read_error_frame(CAN_ERR_CRTL, bytes([0, CAN_ERR_CRTL_TX_PASSIVE | CAN_ERR_CRTL_RX_WARNING]))
    assert passive.state == "passive" and passive.counters is None   # passive outranks warning
    assert read_error_frame(CAN_ERR_CRTL, bytes([0, CAN_ERR_CRTL_ACTIVE])).state == "active"
    other = read_error_frame(CAN_ERR_PROT, bytes(8))
    assert (other.state, other.bus_off, other.text) == (None, None, "protocol-violation")
    assert read_error_frame(0x1000, b"").text == "class 0x1000"


def test_bus_off_and_restart() -> None:
    assert (read_error_frame(CAN_ERR_BUSOFF, bytes(8)).state, read_error_frame(CAN_ERR_BUSOFF, bytes(8)).bus_off) == (
        "bus_off", True)
    assert read_error_frame(CAN_ERR_RESTARTED, bytes(8)).bus_off is False
    both = read_error_frame(CAN_ERR_RESTARTED | CAN_ERR_BUSOFF, bytes(8))
    assert (both.state, both.bus_off) == ("bus_off", True)   # a bus-off in the same frame wins


def test_error_frame_builds_an_extended_error_frame() -> None:
    f = error_frame(CAN_ERR_BUSOFF)
    assert (f.arbitration_id, f.data, f.is_error_frame, f.is_extended_id) == (CAN_ERR_BUSOFF, bytes(8), True, True)
