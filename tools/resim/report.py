"""The re-simulation's results and their report: the per-car table and verdict, or JSON (pure)."""
from __future__ import annotations

from dataclasses import asdict, dataclass, field
from typing import Any

from tools.resim.compare import Mismatch
from tools.resim.tags import TagCheck


@dataclass
class RobotResult:
    """Re-simulation of one car, compared with its log.

    ``identical_bytes``/``identical_values`` count compared pairs whose payload
    bytes / decoded torques and enable agree.
    """

    robot: str
    node_id: int
    logged: int
    resim: int
    compared: int
    identical_bytes: int
    identical_values: int
    first_mismatch: Mismatch | None
    max_abs_dtorque_nm: float
    mean_abs_dtorque_nm: float
    enable_differs: int
    logged_enabled: int = 0              #: logged commands with the driver enabled (torque applied)
    steps: int = 0
    stopped: str | None = None           #: why the re-simulation stopped early, if it did
    rejected_frames: dict[str, int] = field(default_factory=dict)
    beacons_published: int = 0
    missing_beacons: int = 0             #: neighbour beacons a step wanted that the log lacks

    def exact(self) -> bool:
        """Every command identical, as many as logged, and the run completed."""
        return (self.stopped is None and self.logged == self.resim == self.compared == self.identical_bytes
                and self.compared > 0)


@dataclass
class ResimReport:
    """A whole log's re-simulation."""

    path: str
    scenario: str
    lockstep: bool
    basis: str
    robots: list[RobotResult]
    recorder_can_gaps: int | None = None
    tags: TagCheck | None = None         #: the logged beacons' and references' tags (None: not checked)

    def ok(self) -> bool:
        """No logged tag failed, and in lockstep every car exact (in real time exact agreement is not expected)."""
        if self.tags is not None and not self.tags.ok():
            return False
        return all(r.exact() for r in self.robots) if self.lockstep else True


def _t_iso(t_ns: int | None) -> str:
    if t_ns is None:
        return "-"
    import datetime as _dt

    return _dt.datetime.fromtimestamp(t_ns / 1e9, _dt.timezone.utc).strftime("%H:%M:%S.%f")[:-3] + " UTC"


def format_report(rep: ResimReport) -> str:
    """The per-car table and verdict, as printed by ``dualbeacon replay --resim``."""
    lines = [f"dualbeacon replay --resim: {rep.path} (scenario {rep.scenario})",
             f"  {rep.basis}"]
    if rep.lockstep:
        lines.append("  lockstep log: every motor command must agree exactly (payload bytes, CRC and counter "
                     "included; decoded torques and enable too)")
    else:
        lines.append("  real-time log: exact agreement is NOT expected (the timer decided which beacons and "
                     "sensor sets each step used); differences are reported as statistics")
    if rep.recorder_can_gaps:
        lines.append(f"  the recorder lost {rep.recorder_can_gaps} CAN frame(s) in this log (counter gaps in its "
                     f"loss_summary): the cars' inputs are incomplete, so agreement ends where frames are missing")
    if rep.tags is not None:
        lines.append(rep.tags.text())
    head = ("robot", "node", "logged", "resim", "compared", "same bytes", "same values", "max |dT| N·m",
            "first mismatch")
    rows = []
    for r in rep.robots:
        fm = r.first_mismatch
        rows.append((r.robot, str(r.node_id), str(r.logged), str(r.resim), str(r.compared), str(r.identical_bytes),
                     str(r.identical_values), f"{r.max_abs_dtorque_nm:.4f}",
                     "-" if fm is None else f"step {fm.step} (t = {fm.t_s:.3f} s)"))
    w = [max(len(h), *(len(row[i]) for row in rows)) if rows else len(h) for i, h in enumerate(head)]
    lines.append(("  " + "  ".join(h.ljust(w[i]) for i, h in enumerate(head))).rstrip())
    for row in rows:
        lines.append(("  " + "  ".join(c.ljust(w[i]) for i, c in enumerate(row))).rstrip())
    for r in rep.robots:
        if r.stopped:
            lines.append(f"  {r.robot}: {r.stopped}")
        if r.missing_beacons:
            lines.append(f"  {r.robot}: {r.missing_beacons} neighbour beacon(s) a step used are not in the log "
                         f"(recorder loss?): the car was re-simulated without them, as the firmware would be")
        if r.rejected_frames:
            lines.append(f"  {r.robot}: frames rejected by the E2E check: {r.rejected_frames}")
        fm = r.first_mismatch
        if fm is not None and rep.lockstep:
            what = "bytes and values" if fm.bytes_differ and fm.values_differ else \
                "bytes only (same torques and enable)" if fm.bytes_differ else "values"
            lines.append(f"  {r.robot}: first mismatch at step {fm.step}, t = {fm.t_s:.3f} s (logged at "
                         f"{_t_iso(fm.log_time_ns)}): {what} differ")
            lines.append(f"      logged: {fm.logged.text() if fm.logged else '(none: the log has no command here)'}")
            lines.append(f"      resim:  {fm.resim.text() if fm.resim else '(none: the re-simulation ended)'}")
        if not rep.lockstep:
            lines.append(f"  {r.robot}: mean |dT| {r.mean_abs_dtorque_nm:.4f} N·m, max |dT| "
                         f"{r.max_abs_dtorque_nm:.4f} N·m, enable differs in {r.enable_differs} of {r.compared}")
    if rep.tags is not None and not rep.tags.ok():
        lines.append("resim: TAGS FAILED: logged beacons or references are not what their senders signed")
    if rep.lockstep:
        exact = all(r.exact() for r in rep.robots)
        lines.append("resim: EXACT: every motor command identical" if exact
                     else "resim: MISMATCH: the re-simulated commands differ from the log")
    else:
        lines.append("resim: done (real-time log: statistics only)")
    return "\n".join(lines)


def report_json(rep: ResimReport) -> dict[str, Any]:
    """The report as a JSON-able dict (``dualbeacon replay --resim --json``)."""
    robots = []
    for r in rep.robots:
        d = asdict(r)
        d["exact"] = r.exact()
        robots.append(d)
    return {"log": rep.path, "scenario": rep.scenario, "lockstep": rep.lockstep, "basis": rep.basis,
            "exact_expected": rep.lockstep, "recorder_can_gaps": rep.recorder_can_gaps, "ok": rep.ok(),
            "tags": asdict(rep.tags) if rep.tags is not None else None,
            "robots": robots}
