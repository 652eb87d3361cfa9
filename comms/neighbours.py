"""Neighbour table with staleness, and the stateful beacon validator. Both pure.

No clock inside: every method takes ``now_s``, the *receiver's* clock [s]
(the same clock for every call on one object). Staleness is judged from the
receive time, never from the sender's ``timestamp_s``, so unsynchronised
clocks across hosts do not matter.

A neighbour is *fresh* while ``now_s - rx_s <= stale_periods * beacon_period_s``
(3 beacon periods by default). A stale or never-heard neighbour is *missing*:
it leaves the consensus sum, and the car is DEGRADED while any neighbour it
should hear is missing. It comes back with the next accepted beacon.
"""
from __future__ import annotations

from collections.abc import Iterable

from comms.messages import REJECT_REASONS, Beacon, decode_beacon
from base.errors import BeaconRejected


class NeighbourTable:
    """Last accepted beacon of each neighbour, and its receive time.

    Parameters
    ----------
    expected_ids : iterable of str
        The neighbours this car should hear (per the scenario graph), in order.
    beacon_period_s : float
        Nominal beacon period [s] (1 / beacon_hz).
    stale_periods : float, optional
        A beacon older than this many periods is stale (default 3).
    """

    def __init__(self, expected_ids: Iterable[str], beacon_period_s: float, stale_periods: float = 3) -> None:
        if not beacon_period_s > 0 or not stale_periods > 0:
            raise ValueError("beacon_period_s and stale_periods must be > 0")
        self.expected_ids: tuple[str, ...] = tuple(expected_ids)
        self.beacon_period_s = float(beacon_period_s)
        self.stale_periods = float(stale_periods)
        self._last: dict[str, tuple[Beacon, float]] = {}

    @property
    def timeout_s(self) -> float:
        """Age beyond which a neighbour is stale [s]."""
        return self.stale_periods * self.beacon_period_s

    def update(self, beacon: Beacon, now_s: float) -> bool:
        """Store a beacon received at ``now_s``.

        Parameters
        ----------
        beacon : Beacon
            An accepted beacon (ordering is the validator's job).
        now_s : float
            Receive time [s].

        Returns
        -------
        bool
            False (and nothing stored) when the sender is not an expected neighbour.
        """
        if beacon.robot_id not in self.expected_ids:
            return False
        self._last[beacon.robot_id] = (beacon, float(now_s))
        return True

    def forget(self, robot_id: str) -> None:
        """Drop a neighbour's entry (e.g. its liveliness token went away)."""
        self._last.pop(robot_id, None)

    def age_s(self, robot_id: str, now_s: float) -> float | None:
        """Age of the neighbour's last beacon [s], or None if never heard."""
        e = self._last.get(robot_id)
        return None if e is None else float(now_s) - e[1]

    def _is_fresh(self, rid: str, now_s: float) -> bool:
        e = self._last.get(rid)
        return e is not None and now_s - e[1] <= self.timeout_s

    def fresh(self, now_s: float) -> dict[str, Beacon]:
        """Fresh neighbours' last beacons, in expected order.

        Returns
        -------
        dict of str to Beacon
        """
        return {r: self._last[r][0] for r in self.expected_ids if self._is_fresh(r, now_s)}

    def missing(self, now_s: float) -> list[str]:
        """Expected neighbours that are stale or were never heard, in expected order."""
        return [r for r in self.expected_ids if not self._is_fresh(r, now_s)]

    def degraded(self, now_s: float) -> bool:
        """True while any expected neighbour is missing."""
        return bool(self.missing(now_s))

    def isolated(self, now_s: float) -> bool:
        """True when no neighbour at all is fresh (also when none is expected)."""
        return not self.fresh(now_s)

    def last_seq(self, robot_id: str) -> int | None:
        """Sequence number of the neighbour's last stored beacon, or None."""
        e = self._last.get(robot_id)
        return None if e is None else e[0].seq


class BeaconValidator:
    """Decode, check and count incoming beacons; never raises to the caller.

    Rejections (counted in :attr:`counts` by reason, see
    :data:`comms.messages.REJECT_REASONS`): ``decode``, ``version``,
    ``non_finite``, ``sender_mismatch`` (robot id differs from the key) and
    ``sequence`` (a sender's seq repeats or goes backwards). With
    ``expected_ids``, beacons from others are counted as ``unexpected``.

    A restarted sender starts again at a low seq. Such a beacon is accepted
    as a restart (counted in ``counts["restart"]``, not a rejection) when the
    sender's previous accepted beacon is older than ``restart_after_s``, or
    after :meth:`forget` (called when the sender's liveliness token goes away).

    Parameters
    ----------
    expected_ids : iterable of str or None, optional
        Accept only these senders (None: anyone).
    restart_after_s : float or None, optional
        Silence [s] after which a lower seq is taken as a restart (None: never).
    """

    def __init__(self, expected_ids: Iterable[str] | None = None, restart_after_s: float | None = None) -> None:
        self.expected_ids = None if expected_ids is None else frozenset(expected_ids)
        self.restart_after_s = restart_after_s
        self.counts: dict[str, int] = {r: 0 for r in REJECT_REASONS}
        self.counts.update(unexpected=0, internal=0, restart=0)
        self.accepted = 0
        self._last: dict[str, tuple[int, float]] = {}

    @property
    def rejected(self) -> int:
        """Total rejections."""
        return sum(v for k, v in self.counts.items() if k != "restart")

    def forget(self, robot_id: str) -> None:
        """Forget a sender's sequence, so its next beacon is accepted whatever its seq."""
        self._last.pop(robot_id, None)

    def accept(self, key: str, payload: bytes, now_s: float) -> Beacon | None:
        """Validate one received payload.

        Parameters
        ----------
        key : str
            Key expression it arrived on.
        payload : bytes
            Received bytes.
        now_s : float
            Receive time [s] (receiver's clock).

        Returns
        -------
        Beacon or None
            The beacon, or None when rejected (and counted).
        """
        try:
            b = decode_beacon(payload, key)
            if self.expected_ids is not None and b.robot_id not in self.expected_ids:
                self.counts["unexpected"] += 1
                return None
            prev = self._last.get(b.robot_id)
            if prev is not None and b.seq <= prev[0]:
                if self.restart_after_s is not None and now_s - prev[1] > self.restart_after_s:
                    self.counts["restart"] += 1
                else:
                    raise BeaconRejected("sequence", f"{b.robot_id}: seq {b.seq} after {prev[0]}")
            self._last[b.robot_id] = (b.seq, float(now_s))
            self.accepted += 1
            return b
        except BeaconRejected as exc:
            self.counts[exc.reason] = self.counts.get(exc.reason, 0) + 1
            return None
        except Exception:  # noqa: BLE001 - a bad payload must never reach the caller
            self.counts["internal"] += 1
            return None
