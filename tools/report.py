"""``dualbeacon report DIR [DIR ...]``: the paper's claims beside a run's measured figures.

Reads ``DIR/run.mcap`` (from ``sim`` or ``sitl``; the scenario travels in the log's
metadata), prints one table per run and, given several runs, the claims that compare
them. ``--figures`` also redraws the paper's figures from the log.
"""
from __future__ import annotations

import argparse
import json
import pathlib
import sys
import textwrap
from typing import Any, NamedTuple

import numpy as np

from tools.claims import Claim, compare, evaluate
from tools.truthtable import format_model_vs_truth, model_vs_truth
from tools.runlog import RunData, read_run


def add_arguments(p: argparse.ArgumentParser) -> None:
    p.add_argument("runs", nargs="+", help="run directories (or run.mcap files)")
    p.add_argument("--figures", action="store_true", help="(re)draw the figures from the log into DIR/figures/")
    p.add_argument("--json", action="store_true", help="print the claims as JSON instead of a table")


def _fmt(v: float | None) -> str:
    return "-" if v is None else f"{v:.4g}"


def print_claims(title: str, claims: list[Claim], file=sys.stdout) -> None:
    print(f"\n{title}", file=file)
    rows = [("claim", "the paper says", "measured", "limit", "unit", "")]
    for c in claims:
        rows.append((c.key, c.paper, _fmt(c.measured), _fmt(c.limit), c.unit,
                     {True: "ok", False: "FAIL", None: ""}[c.ok]))
    w = [min(max(len(r[i]) for r in rows), 70) for i in range(6)]
    for i, r in enumerate(rows):
        print("  ".join(str(c)[:70].ljust(w[j]) for j, c in enumerate(r)).rstrip(), file=file)
        if i == 0:
            print("  ".join("-" * x for x in w), file=file)


#: A pause of the plant's ground truth longer than this many control periods is reported (a car
#: faults when its sensor frames stop for 3).
PAUSE_PERIODS = 3


def _paused_within(rx: np.ndarray, t0: float, t1: float, limit: float) -> bool:
    """True when the receive times ``rx`` [s] have a gap longer than ``limit`` overlapping ``[t0, t1]`` by half of it."""
    gap_start, gap_end = rx[:-1], rx[1:]
    overlap = np.minimum(gap_end, t1) - np.maximum(gap_start, t0)
    return bool(np.any((gap_end - gap_start > limit) & (overlap > 0.5 * limit)))


def _gaps(rx: np.ndarray, limit: float, unrecorded: tuple[float, ...] = ()) -> tuple[np.ndarray, np.ndarray]:
    """Start and end [s] of each gap longer than ``limit`` [s] in the receive times ``rx``, but those that
    span an instant of ``unrecorded`` (a recorder's death [wall s]: the log's gap, not the stream's)."""
    late = np.flatnonzero(np.diff(rx) > limit)
    a, b = rx[late], rx[late + 1]
    for t in unrecorded:
        keep = ~((a <= t) & (t <= b))
        a, b = a[keep], b[keep]
    return a, b


def _firmware_pauses(data: RunData, limit: float, dead: frozenset[str] = frozenset(),
                     unrecorded: tuple[float, ...] = ()) -> list[str]:
    """A line per car whose MotorCommand frames paused longer than ``limit`` [s] while the plant ran on
    (no gap of the plant's overlaps it by half of ``limit``, the test the plant's line names its firmwares
    by), and one that says why a firmware pauses."""
    from sim_plant.nodes import WATCHDOG_S

    t_ref = data.imu_rx_s[0] if len(data.imu_rx_s) else None
    lines = []
    for rid, cmd in data.cmd_rx_s.items():
        if rid in dead:              # its firmware died: the launcher's lines say when and what followed
            continue
        alone = [(a, b) for a, b in zip(*_gaps(cmd, limit, unrecorded)) if not _paused_within(data.imu_rx_s, a, b, limit)]
        if not alone:
            continue
        a, b = max(alone, key=lambda g: g[1] - g[0])
        dog = ("longer than the motor driver's watchdog: it cut the torque, and the car faulted" if b - a > WATCHDOG_S
               else "within the motor driver's watchdog")
        lines.append(f"firmware {rid}'s motor commands paused {len(alone)} time(s) for more than {limit * 1e3:g} ms "
                     f"while the plant ran on; the longest, {(b - a) * 1e3:.0f} ms, ended "
                     f"{b - (cmd[0] if t_ref is None else t_ref):.2f} s into the run ({dog}).")
    if lines:
        lines.append(f"A firmware pauses when its process does not get a CPU in time. Past the driver's "
                     f"{WATCHDOG_S * 1e3:g} ms watchdog the car faults, by design (torque to zero). On shared or "
                     "virtual CPUs a stall of the host is enough: rerun on a quieter machine, or use --lockstep.")
    return lines


#: launcher events that "what happened" leaves out (a restart's announcement; the restart itself is listed)
_QUIET_EVENTS = ("restart-due",)


def _rejoin(log: pathlib.Path, rid: str, after_wall_s: float, t0_wall_s: float | None, ids: list[str],
            fell: bool) -> str:
    """What a restarted firmware did, from the telemetry after ``after_wall_s`` [wall s]: rejoined (balancing
    again) or stayed off, and whether the other cars (``ids``) count it at the end."""
    from mcap.reader import make_reader

    from tools.runlog import cause_names

    seen: list[tuple[float, str, int]] = []
    last_missing: dict[str, list[str]] = {}
    with open(log, "rb") as f:
        for _s, c, m in make_reader(f).iter_messages(topics=[f"/robot/{r}/telemetry" for r in ids]):
            if m.log_time * 1e-9 <= after_wall_s:
                continue
            d = json.loads(m.data)
            who = c.topic.split("/")[2]
            if who == rid:
                seen.append((m.log_time * 1e-9, str(d.get("mode", "?")), int(d.get("fault_cause", 0))))
            else:
                last_missing[who] = list(d.get("missing_neighbours", []))
    if not seen:
        return f"{rid}: its restarted firmware sent no telemetry"

    def at(wall: float) -> str:
        return f"t = {wall - t0_wall_s:.2f} s" if t0_wall_s is not None else f"{wall - after_wall_s:.2f} s after the restart"

    out = [r for r, miss in sorted(last_missing.items()) if rid in miss]
    kept = (f"; at the end {', '.join(out)} kept it out of the consensus" if out else
            "; at the end every other car counted it" if last_missing else "")
    ok = [x for x in seen if x[1] in ("balancing", "degraded")]
    if ok:
        return f"{rid}: rejoined at {at(ok[0][0])}, {ok[0][1]} again{kept}"
    mode, cause = seen[-1][1], seen[-1][2]
    why = f", cause {cause_names(cause)}" if cause else ""
    fallen = ": its car fell while its firmware was down, and a fallen car is not re-armed" if fell else ""
    return (f"{rid}: its restarted firmware was back at {at(seen[0][0])} but its car stays off ({mode}{why}, "
            f"torque off){fallen}{kept}")


class Journal(NamedTuple):
    """What ``report`` takes from the launcher's journal."""

    lines: list[str]                 # one per event (faults, deaths, restarts, rejoins)
    dead: frozenset[str]             # robot ids whose firmware died
    died_at: dict[str, float]        # plant time of each one's first death [s]
    unrecorded: tuple[float, ...]    # wall times of the recorder's deaths [s]


def launcher_lines(log: pathlib.Path, data: RunData) -> Journal:
    """The launcher's journal (``dualbeacon sitl``'s supervision) as :class:`Journal`."""
    from tools.runparts import supervision

    events, t0 = supervision(log)
    lines, dead, died_at = [], set(), {}
    for e in events:
        if e["kind"] in _QUIET_EVENTS:
            continue
        t = e.get("t_s")
        at = f"t = {t:.2f} s" if t is not None else "before the plant's first step"
        lines.append(f"launcher, {at}: {e['text']}")
        name = str(e["name"])
        if name.startswith("firmware-") and e["kind"] == "death":
            dead.add(name[len("firmware-"):])
            if t is not None:
                died_at.setdefault(name[len("firmware-"):], float(t))
        if name.startswith("firmware-") and e["kind"] == "restart":
            rid = name[len("firmware-"):]
            lines.append(_rejoin(log, rid, float(e["wall_s"]), t0, data.scenario.robot_ids, rid in data.fell_at_s))
    rec = tuple(float(e["wall_s"]) for e in events if e["kind"] == "death" and e["name"] == "recorder")
    return Journal(lines, frozenset(dead), died_at, rec)


def _formation_without(data: RunData, dead: frozenset[str], events_t: dict[str, float]) -> list[str]:
    """The formation error of the cars whose firmware never died, from the first death to the end [m]."""
    from tools.claims import formation_error

    ids = data.scenario.robot_ids
    alive = [i for i, r in enumerate(ids) if r not in dead]
    if not dead or len(alive) < 2 or not events_t:
        return []
    t0 = min(events_t.values())
    sel = data.series.t_s >= t0
    if not sel.any():
        return []
    off = np.array([data.scenario.robots[i].offset_m for i in alive])
    err = formation_error(data.series.x_m[sel][:, alive], off)
    names = ", ".join(ids[i] for i in alive)
    return [f"{names} (no firmware death) from t = {t0:.2f} s to the end: formation error at most "
            f"{err.max() * 1e3:.1f} mm ({'within' if err.max() <= 0.05 else 'beyond'} the claims' 0.05 m)"]


def what_happened(data: RunData, log: pathlib.Path | None = None) -> list[str]:
    """One line per incident of a run: the launcher's journal (from ``log``, a SITL ``run.mcap``), each car's
    first FAULT (with its cause) and its fall, and for a real-time SITL run the pauses of the plant (gaps in
    its IMU frames' receive times) and those of each firmware while the plant ran on (gaps in its MotorCommand
    frames' receive times) that no death explains."""
    from firmware_py.safety import Mode
    from tools.runlog import cause_names

    lines, dead, died_at, unrecorded = launcher_lines(log, data) if log is not None else \
        Journal([], frozenset(), {}, ())
    lines += _formation_without(data, dead, died_at)
    if unrecorded:
        t = data.series.t_s
        for k in np.flatnonzero(np.diff(t) > 0.1):
            lines.append(f"the log has no ground truth from t = {t[k]:.2f} s to {t[k + 1]:.2f} s (the recorder was "
                         "down); the claims are measured on the rest")
    for rid in data.scenario.robot_ids:
        tel = data.telemetry.get(rid, {})
        mode, t = tel.get("mode_code"), tel.get("timestamp_s")
        if mode is not None and t is not None and len(mode) == len(t) and (mode == Mode.FAULT).any():
            i = int(np.argmax(mode == Mode.FAULT))
            cause = tel.get("fault_cause")
            why = f" ({cause_names(int(cause[i]))})" if cause is not None and len(cause) == len(mode) else ""
            lines.append(f"{rid}: FAULT{why} at t = {t[i]:.2f} s")
        if rid in data.fell_at_s:
            lines.append(f"{rid}: fell at t = {data.fell_at_s[rid]:.2f} s")
    rx = data.imu_rx_s
    if data.mode == "realtime" and len(rx) > 1:
        limit = PAUSE_PERIODS / data.scenario.rates.control_hz
        plant = _gaps(rx, limit, unrecorded)
        if len(plant[0]):
            k = int(np.argmax(plant[1] - plant[0]))
            t0, t1 = plant[0][k], plant[1][k]
            with_it = [rid for rid, c in data.cmd_rx_s.items() if _paused_within(c, t0, t1, limit)]
            who = (f"firmware {', '.join(with_it)} paused with it, so the machine (or one of its CPUs) "
                   "stalled, not only the plant" if with_it else "no firmware's commands paused with it")
            lines.append(f"the plant's IMU frames of {data.scenario.robot_ids[0]} paused {len(plant[0])} time(s) for more "
                         f"than {limit * 1e3:g} ms ({PAUSE_PERIODS} control periods); the longest, "
                         f"{(t1 - t0) * 1e3:.0f} ms, ended {t1 - rx[0]:.2f} s into the run, and {who}. In real "
                         f"time a car faults when its sensor frames stop for {PAUSE_PERIODS} periods, and a pause of "
                         "the plant process or of the whole machine (shared or virtual CPUs) is enough: rerun on a "
                         "quieter machine, or use --lockstep.")
        lines += _firmware_pauses(data, limit, dead, unrecorded)
    return lines


def security_line(run: str) -> str | None:
    """Whether the run was secured (or why not), and the Zenoh messages its recorder rejected, by reason and
    by the sender they claimed (its ``/zenoh/rejected`` topic; the ``loss_summary`` totals when the log has
    no such topic); None for a log without the recorder's ``security`` metadata (``sim``, older logs)."""
    from mcap.reader import make_reader

    p = pathlib.Path(run)
    p = p if p.suffix == ".mcap" else p / "run.mcap"
    sec = summary = None
    reasons: dict[str, int] = {}
    claimed: dict[str, int] = {}
    try:
        with p.open("rb") as f:
            reader = make_reader(f)
            for m in reader.iter_metadata():
                if m.name == "security":
                    sec = dict(m.metadata)
                elif m.name == "loss_summary":
                    summary = json.loads(m.metadata.get("zenoh_rejected", "{}"))
            f.seek(0)
            for _s, _ch, msg in make_reader(f).iter_messages(topics=["/zenoh/rejected"]):
                d = json.loads(msg.data)
                reasons[d["reason"]] = reasons.get(d["reason"], 0) + 1
                who = d.get("sender_claimed") or "(unsigned)"
                claimed[who] = claimed.get(who, 0) + 1
    except Exception:  # noqa: BLE001 - the claims above were read from the same file; this line is extra
        if sec is None:
            return None
    if sec is None:
        return None
    why = sec.get("insecure_because")
    how = ("secured (mutual TLS, ACL, signed beacons and references)" if sec.get("secured") == "true"
           else f"INSECURE ({why})" if why else "INSECURE")
    got = dict(sorted(reasons.items())) or {k: v for k, v in (summary or {}).items() if v}
    if not got:
        return f"security: {how}; Zenoh messages the recorder rejected: none"
    by = f", claiming to be {dict(sorted(claimed.items()))}" if claimed else ""
    return f"security: {how}; Zenoh messages the recorder rejected: {sum(got.values())} {got}{by}"


def main(args: argparse.Namespace) -> int:
    runs = {}
    failed = 0
    out: dict[str, Any] = {}
    for d in args.runs:
        data = read_run(d)
        claims = evaluate(data.scenario, data.series)
        runs[data.scenario.name] = (data.scenario, data.series)
        failed += sum(c.ok is False for c in claims)
        out[str(d)] = [c.as_dict() for c in claims]
        log = pathlib.Path(d)
        incidents = what_happened(data, log / "run.mcap" if log.is_dir() else log)
        out.setdefault("model_vs_truth", {})[str(d)] = [dict(zip(("robot", "parameter", "model", "truth"), r))
                                                        for r in model_vs_truth(data.scenario)]
        if incidents:
            out.setdefault("incidents", {})[str(d)] = incidents
        if not args.json:
            print_claims(f"== {d}: {data.scenario.name} ({data.scenario.observer}, "
                         f"{'directed' if data.scenario.topology.directed else 'undirected'}, "
                         f"{len(data.scenario.robots)} cars, {data.scenario.duration_s:g} s)", claims)
            if incidents:
                print("\nwhat happened:")
                for line in incidents:
                    print(textwrap.fill(line, 110, initial_indent="  ", subsequent_indent="    "))
            differs = format_model_vs_truth(model_vs_truth(data.scenario))
            if differs:
                print("\nthe simulated cars (truth) beside the cars their firmwares know (model):")
                print("\n".join(differs))
            sec_line = security_line(d)
            if sec_line:
                print(f"\n{sec_line}")
        if args.figures:
            from tools.figures import draw_figures

            base = pathlib.Path(d)
            base = base.parent if base.suffix == ".mcap" else base
            paths = draw_figures(data.scenario, data.series, base / "figures")
            if not args.json:
                print(f"figures: {', '.join(str(p) for p in paths)}")
    cross = compare(runs)
    if cross:
        failed += sum(c.ok is False for c in cross)
        out["comparisons"] = [c.as_dict() for c in cross]
        if not args.json:
            print_claims("== comparisons between runs", cross)
    if args.json:
        print(json.dumps(out, indent=2))
    else:
        print(f"\n{'all claims hold' if not failed else f'{failed} claim(s) do not hold'}")
    return 0 if not failed else 1
