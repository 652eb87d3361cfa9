"""The recorder's "nothing lost" accounting: what arrived against the senders' own counters.

Every safety frame's 4-bit rolling counter is checked per arbitration id (a
jump of d > 1 counts d - 1 lost frames of that node), every beacon /
telemetry / reference / plant sequence number per sender, and the log's own
queue drops. :meth:`LossAccounting.summary` is what goes into the MCAP
metadata record ``loss_summary``; :func:`print_loss_summary` prints it.
"""
from __future__ import annotations

import sys
from dataclasses import dataclass, field
from typing import Any, Mapping

from hal import codec

__all__ = ["SeqTrack", "LossAccounting", "lost_total", "print_loss_summary"]


@dataclass
class SeqTrack:
    """One sender's sequence numbers: how many arrived, how many are missing, how many came again."""

    received: int = 0
    gaps: int = 0          # missing sequence numbers
    repeats: int = 0       # same or older number again
    last: int | None = None

    def see(self, seq: int, modulo: int | None = None) -> int:
        """Record one sequence number; return how many were missing before it."""
        self.received += 1
        missing = 0
        if self.last is not None:
            d = (seq - self.last) % modulo if modulo else seq - self.last
            if d == 0 or (modulo is None and d < 0):
                self.repeats += 1
                return 0
            missing = d - 1
            self.gaps += missing
        self.last = seq
        return missing



@dataclass
class LossAccounting:
    """Counts what the recorder received against the senders' own counters.

    Attributes
    ----------
    can_frames : dict[int, int]
        Frames received per CAN node id (0 = not a protocol id).
    can_counters : dict[int, SeqTrack]
        Rolling-counter tracking per arbitration id (safety frames only).
    decode_errors : dict[str, int]
        Decode failures by reason.
    zenoh : dict[str, SeqTrack]
        Sequence tracking per ``<kind>/<robot>`` (beacon, telemetry, reference).
    zenoh_rejected : dict[str, int]
        Zenoh payloads that failed decoding, by reason.
    can_malformed : int
        Datagrams on the CAN channel that were no frame (udp_multicast), dropped by the bus.
    """

    can_frames: dict[int, int] = field(default_factory=dict)
    can_counters: dict[int, SeqTrack] = field(default_factory=dict)
    decode_errors: dict[str, int] = field(default_factory=dict)
    error_frames: int = 0
    can_malformed: int = 0
    zenoh: dict[str, SeqTrack] = field(default_factory=dict)
    zenoh_rejected: dict[str, int] = field(default_factory=dict)
    zenoh_unknown_keys: int = 0

    def summary(self, log_dropped: int = 0, names: Mapping[int, str] | None = None) -> dict[str, Any]:
        """A JSON-able summary; ``*_gaps_total`` are the "nothing lost" figures (should be 0)."""
        names = names or {}
        per_node: dict[str, dict[str, int]] = {}
        for node, n in sorted(self.can_frames.items()):
            per_node[names.get(node, f"node{node}")] = {"frames": n, "counter_gaps": 0, "counter_repeats": 0}
        for arb, tr in self.can_counters.items():
            node = arb >> codec.NODE_SHIFT
            d = per_node.setdefault(names.get(node, f"node{node}"), {"frames": 0, "counter_gaps": 0,
                                                                      "counter_repeats": 0})
            d["counter_gaps"] += tr.gaps
            d["counter_repeats"] += tr.repeats
        zen = {k: {"received": t.received, "gaps": t.gaps, "repeats": t.repeats} for k, t in sorted(self.zenoh.items())}
        return {
            "can_frames_total": sum(self.can_frames.values()),
            "can_counter_gaps_total": sum(t.gaps for t in self.can_counters.values()),
            "can_counter_repeats_total": sum(t.repeats for t in self.can_counters.values()),
            "can_decode_errors_total": sum(self.decode_errors.values()),
            "can_error_frames": self.error_frames,
            "can_malformed_total": self.can_malformed,
            "beacon_gaps_total": sum(t.gaps for k, t in self.zenoh.items() if k.startswith("beacon/")),
            "telemetry_gaps_total": sum(t.gaps for k, t in self.zenoh.items() if k.startswith("telemetry/")),
            "reference_gaps_total": sum(t.gaps for k, t in self.zenoh.items() if k.startswith("reference")),
            "plant_gaps_total": sum(t.gaps for k, t in self.zenoh.items() if k == "plant"),
            "zenoh_received_total": sum(t.received for t in self.zenoh.values()),
            "zenoh_rejected_total": sum(self.zenoh_rejected.values()),
            "zenoh_unknown_keys": self.zenoh_unknown_keys,
            "mcap_dropped": int(log_dropped),
            "can_per_node": per_node,
            "can_decode_errors": dict(self.decode_errors),
            "zenoh_per_sender": zen,
            "zenoh_rejected": dict(self.zenoh_rejected),
        }


def lost_total(summary: Mapping[str, Any]) -> int:
    """Everything counted as lost in a :meth:`LossAccounting.summary` (0 = nothing lost)."""
    return int(summary["can_counter_gaps_total"] + summary["beacon_gaps_total"] + summary["telemetry_gaps_total"]
               + summary["reference_gaps_total"] + summary["plant_gaps_total"] + summary["mcap_dropped"])



def print_loss_summary(s: Mapping[str, Any], path: str = "", out: Any = None) -> None:
    """Print the loss accounting in a few lines."""
    out = out or sys.stdout
    p = lambda *a: print(*a, file=out)  # noqa: E731
    verdict = "nothing lost" if s.get("lost_total", lost_total(s)) == 0 else "LOSSES"
    p(f"dualbeacon record: {path}: {verdict}")
    p(f"  CAN: {s['can_frames_total']} frames, counter gaps {s['can_counter_gaps_total']}, repeats "
      f"{s['can_counter_repeats_total']}, decode errors {s['can_decode_errors_total']}, error frames {s['can_error_frames']}, "
      f"malformed datagrams {s['can_malformed_total']}")
    for node, d in s["can_per_node"].items():
        p(f"    {node}: {d['frames']} frames, gaps {d['counter_gaps']}, repeats {d['counter_repeats']}")
    p(f"  Zenoh: {s['zenoh_received_total']} samples, beacon gaps {s['beacon_gaps_total']}, telemetry gaps "
      f"{s['telemetry_gaps_total']}, reference gaps {s['reference_gaps_total']}, plant truth gaps "
      f"{s['plant_gaps_total']}, rejected {s['zenoh_rejected_total']}")
    p(f"  MCAP queue drops: {s['mcap_dropped']}")
