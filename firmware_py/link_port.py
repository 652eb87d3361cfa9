"""What the shell needs of its beacon link: the parameter types :class:`comms.link.BeaconLink` and
the re-simulation's log-backed link implement.

A lockstep shell asks for exact beacons and the reference by step (:class:`LockstepLink`); a real-time
one takes the freshest of each with its age (:class:`RealTimeLink`). Both publish their own beacon and
telemetry and wait for their peers at start-up (:class:`BeaconPort`).
"""
from __future__ import annotations

from typing import Any, Mapping, Protocol, Sequence, runtime_checkable

from comms.messages import Beacon, Reference, Telemetry


@runtime_checkable
class BeaconPort(Protocol):
    """Publishing and the peers' presence. Timing contract: the publishes never block (queued)."""

    def publish_beacon(self, beacon: Beacon) -> None: ...

    def publish_telemetry(self, telemetry: Telemetry) -> None: ...

    def alive_peers(self) -> set[str]: ...

    def counters(self) -> dict[str, Any]: ...

    def close(self) -> None: ...


@runtime_checkable
class LockstepLink(BeaconPort, Protocol):
    """Beacons by sequence number and the reference by sender time (lockstep: deterministic).

    Timing contract: :meth:`wait_for` and :meth:`wait_reference` return within ``timeout_s``; the
    others never block.
    """

    def wait_for(self, seq_by_robot: dict[str, int], timeout_s: float) -> bool: ...

    def beacons_at(self, seq_by_robot: dict[str, int]) -> dict[str, Beacon]: ...

    def reference_at(self, t_s: float) -> Reference | None: ...

    def wait_reference(self, timeout_s: float) -> bool: ...


@runtime_checkable
class Snapshot(Protocol):
    """The fresh neighbours' beacons and their ages [s] (:class:`comms.link.Snapshot` is one)."""

    @property
    def neighbours(self) -> Mapping[str, Beacon]: ...

    @property
    def ages_s(self) -> Mapping[str, float]: ...

    @property
    def missing(self) -> Sequence[str]: ...


@runtime_checkable
class RealTimeLink(BeaconPort, Protocol):
    """The freshest beacons and reference, with their ages, on the link's clock (real time).

    Timing contract: nothing blocks; a snapshot is cheap enough for every cycle.
    """

    reference_timeout_s: float

    def now(self) -> float: ...

    def snapshot(self, now_s: float) -> Snapshot: ...

    def reference_received(self) -> tuple[Reference, float] | None: ...
