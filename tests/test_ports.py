"""The shell's parameter types: the HAL's and the link's Protocols, and what implements them.

``runtime_checkable`` checks that every member is there (not the signatures): the real parts and the
re-simulation's stand-ins both pass, and a part that lacks one member does not.
"""
from __future__ import annotations

import subprocess
import sys
import textwrap

import pytest

from firmware_py.link_port import BeaconPort, LockstepLink, RealTimeLink
from hal.bus import CanConfig, open_bus
from hal.car_io import BusMonitor, CarIO, FirmwareIO, FrameBus, MotorSink, SensorSource
from hal.frames import Frame
from tools.resim.log import LoggedFrame
from tools.resim.standins import LogBus, LogCarIO, LogLink


@pytest.fixture
def bus(tmp_path):
    b = open_bus(CanConfig("virtual", f"ports-{id(tmp_path)}"))
    yield b
    b.close()


def test_the_real_bus_and_car_io_are_the_shells_types(bus) -> None:
    assert isinstance(bus, FrameBus)
    io = CarIO(bus, 1)
    assert isinstance(io, FirmwareIO)
    assert all(isinstance(io, p) for p in (SensorSource, MotorSink, BusMonitor))


def test_the_resim_stand_ins_implement_the_shells_types() -> None:
    frame = Frame(1 << 5 | 1, bytes(8), timestamp_s=0.0)
    log_bus = LogBus([LoggedFrame(0, 0, frame)])
    assert isinstance(log_bus, FrameBus)
    assert isinstance(LogCarIO([LoggedFrame(0, 0, frame)], 1), FirmwareIO)
    link = LogLink("B", ["A"], ["A", "B"], {"A": []}, [])
    assert isinstance(link, LockstepLink) and isinstance(link, BeaconPort)
    assert not isinstance(link, RealTimeLink)    # no snapshot: resim runs lockstep only


def test_a_part_missing_one_member_is_not_the_type(bus) -> None:
    """NEGATIVE CONTROL: the checks can fail. A HAL without ``last_status`` is no FirmwareIO, a bus
    without ``set_filters`` no FrameBus; given the member, each is."""

    class Delegate:
        def __init__(self, inner: object, members: tuple[str, ...]) -> None:
            for m in members:
                setattr(self, m, getattr(inner, m))

    hal = Delegate(CarIO(bus, 1), ("read_sensors", "write_motor", "prepare_motor", "send_motor", "send_heartbeat",
                                   "health"))
    assert not isinstance(hal, FirmwareIO)
    setattr(hal, "last_status", None)
    assert isinstance(hal, FirmwareIO)
    frames = Delegate(bus, ("recv", "send", "prepare", "send_prepared", "health"))
    assert not isinstance(frames, FrameBus)
    setattr(frames, "set_filters", bus.set_filters)
    assert isinstance(frames, FrameBus)


def test_the_log_bus_filters_as_a_can_controller_does() -> None:
    """Only standard-id frames matching a (can_id, can_mask) pass; extended-id ones always do."""
    frames = [LoggedFrame(i, 0, Frame(arb, bytes(8), is_extended_id=ext, timestamp_s=0.0))
              for i, (arb, ext) in enumerate([(1 << 5 | 1, False), (2 << 5 | 1, False), (2 << 5 | 1, True)])]
    b = LogBus(frames)
    b.set_filters([(1 << 5, 0x7E0)])
    got = [(f.arbitration_id, f.is_extended_id) for f in iter(b.recv, None)]
    assert got == [(1 << 5 | 1, False), (2 << 5 | 1, True)]
    b2 = LogBus(frames)
    b2.set_filters(None)
    assert len(list(iter(b2.recv, None))) == 3


BEACON_LINK_CHILD = textwrap.dedent("""
    from comms.link import BeaconLink
    from comms.session import loopback_mesh
    from firmware_py.link_port import LockstepLink, RealTimeLink
    (cfg,) = loopback_mesh(1)
    link = BeaconLink(cfg, "portsfleet", "A", [], False)
    try:
        print(isinstance(link, LockstepLink), isinstance(link, RealTimeLink))
    finally:
        link.close()
""")


def test_the_zenoh_beacon_link_is_both_link_types() -> None:
    """A real BeaconLink on loopback (in a child: a process that opened Zenoh must not fork later)."""
    out = subprocess.run([sys.executable, "-c", BEACON_LINK_CHILD], capture_output=True, text=True, timeout=60)
    assert out.returncode == 0, out.stderr[-1000:]
    assert out.stdout.split("\n")[0] == "True True", (out.stdout, out.stderr[-500:])


STATIC_CHECK = textwrap.dedent("""
    from comms.link import BeaconLink
    from firmware_py.link_port import LockstepLink, RealTimeLink
    from firmware_py.loops import TimedShell
    from firmware_py.shell import CarShell
    from hal.bus import CanBus
    from hal.car_io import CarIO, FirmwareIO, FrameBus
    from tools.resim.standins import LogBus, LogCarIO, LogLink


    def check(cio: CarIO, lcio: LogCarIO, cb: CanBus, lb: LogBus, bl: BeaconLink, ll: LogLink, sh: CarShell) -> None:
        a: FirmwareIO = cio
        b: FirmwareIO = lcio
        c: FrameBus = cb
        d: FrameBus = lb
        e: LockstepLink = bl
        f: RealTimeLink = bl
        g: LockstepLink = ll
        h: TimedShell = sh
        i: RealTimeLink = ll   # NEGATIVE CONTROL: no snapshot
""")


def test_the_parameter_types_hold_with_their_signatures(tmp_path) -> None:
    """mypy checks what runtime_checkable cannot: the members' signatures. Every implementation matches
    its Protocol; the one assignment that must not (LogLink as a RealTimeLink) is the only error."""
    pytest.importorskip("mypy")
    import os
    import pathlib

    root = pathlib.Path(__file__).resolve().parent.parent
    src = tmp_path / "static_check.py"
    src.write_text(STATIC_CHECK)
    out = subprocess.run([sys.executable, "-m", "mypy", "--ignore-missing-imports", "--follow-imports=silent",
                          "--cache-dir", str(tmp_path / "cache"), str(src)], capture_output=True, text=True,
                         timeout=300, env=os.environ | {"MYPYPATH": str(root)})
    errors = [line for line in out.stdout.splitlines() if ": error:" in line]
    assert len(errors) == 1 and 'type "LogLink", variable has type "RealTimeLink"' in errors[0], out.stdout[-2000:]
    assert "snapshot" in out.stdout
