"""SITL timing: real-time loop quality, CPU per process, sensor-to-motor latency, lockstep speed.

Everything runs for real: ``dualbeacon sitl`` (launcher, recorder, one firmware per car,
remote, plant) over python-can ``udp_multicast`` inside a private network namespace that
this module enters first (``hal.netns.enter_private_netns``; the children inherit it).
Nothing leaves loopback. Without root (no namespace) the figures are skipped with a note.

Figures (see docs/benchmarks.md):

- period error p50 / p99 / max: from the recorder's kernel receive timestamps
  (SO_TIMESTAMP) of each car's MotorCommand frames on ``/can/<chan>`` in ``run.mcap``:
  |consecutive difference - 5 ms|, pooled over the 3 cars, the first and last 0.5 s of
  stepping dropped. A skipped (overrun) cycle shows as a ~5 ms error here.
  Baseline, same run: a bare Python loop at 200 Hz sleeping to absolute deadlines in one
  process with the firmware's default scheduling (SCHED_FIFO 20 where permitted, else nice -5
  and a 0.1 ms slice), error of its own ``time.monotonic()`` cycle starts.
- overrun share: the firmware's own count (its log line "overruns N") / steps.
- CPU per process: utime+stime from ``/proc/<pid>/stat`` of every child of the launcher
  (sampled every 0.25 s) over the stepping window, as % of one core.
- the machine's pauses, as context for the misses: the longest interval in which no car sent a
  MotorCommand (every firmware paused together; each is its own process, so that is the
  machine), and the host's steal time over the run (``/proc/stat``, busiest CPU). On this VM the
  long pauses come with no steal: the host woke the halted vCPUs late (docs/benchmarks.md).
- sensor-to-motor latency: for each car's Imu frame, the recorder receive time of that
  car's next MotorCommand frame minus the Imu frame's. In real-time mode the firmware's
  timer is not phase-locked to the plant's, so this is up to one period by design; p50
  and p99 are printed.
- lockstep: ``dualbeacon sitl --lockstep --duration 10``; stepping time = first Imu frame
  to last MotorCommand frame (recorder receive times), so start-up is excluded.
  Baseline, same run: the same scenario and duration through ``run_simulation``
  in-process (record=True, as ``dualbeacon sim`` does minus file writing) and the
  ``dualbeacon sim --no-figures --quiet`` command's wall time.
"""
from __future__ import annotations

import json
import os
import pathlib
import re
import shutil
import signal
import subprocess
import sys
import tempfile
import time

import numpy as np

ROOT = pathlib.Path(__file__).resolve().parent.parent
sys.path.insert(0, str(ROOT))

from tools.bench import Figure  # noqa: E402

SCENARIO = ROOT / "scenarios" / "paper" / "first_order_undirected.yaml"
PERIOD = 0.005
RT_SECONDS = 20.0
LOCKSTEP_SECONDS = 10.0
BARE_SECONDS = 5.0
CMD_MOTOR, CMD_IMU = 1, 2
NODE_SHIFT = 5
PY = str(ROOT / ".venv" / "bin" / "python") if (ROOT / ".venv" / "bin" / "python").exists() else sys.executable
CLK_TCK = os.sysconf("SC_CLK_TCK")

BARE_LOOP = r"""
import json, os, sys, time
n, period, prio, nice, slice_s = int(sys.argv[1]), float(sys.argv[2]), int(sys.argv[3]), int(sys.argv[4]), float(sys.argv[5])
sys.path.insert(0, sys.argv[6])
from base.realtime import set_realtime_priority
set_realtime_priority(prio, nice, slice_s)   # as the firmware does (it falls back as the firmware would)
starts = []
nxt = time.monotonic() + period
for _ in range(n):
    w = nxt - time.monotonic()
    if w > 0:
        time.sleep(w)
    starts.append(time.monotonic())
    nxt += period
print(json.dumps(starts))
"""


def _pct(a: np.ndarray, q: float) -> float:
    return float(np.percentile(a, q)) if len(a) else float("nan")


def _bare_loop(prio: int, nice: int, slice_s: float) -> np.ndarray:
    n = int(BARE_SECONDS / PERIOD)
    out = subprocess.run([PY, "-c", BARE_LOOP, str(n), repr(PERIOD), str(prio), str(nice), repr(slice_s), str(ROOT)],
                         capture_output=True, text=True,
                         timeout=BARE_SECONDS + 30, check=True).stdout
    starts = np.array(json.loads(out))
    return np.abs(np.diff(starts) - PERIOD)


# ---------------------------------------------------------------- /proc sampling
def _children(ppid: int) -> list[int]:
    kids = []
    for d in os.listdir("/proc"):
        if not d.isdigit():
            continue
        try:
            with open(f"/proc/{d}/stat") as f:
                st = f.read()
        except OSError:
            continue
        fields = st[st.rfind(")") + 2:].split()
        if int(fields[1]) == ppid:
            kids.append(int(d))
    return kids


def _cpu_s(pid: int) -> float | None:
    try:
        with open(f"/proc/{pid}/stat") as f:
            st = f.read()
    except OSError:
        return None
    fields = st[st.rfind(")") + 2:].split()
    return (int(fields[11]) + int(fields[12])) / CLK_TCK


def _name(pid: int) -> str:
    try:
        argv = pathlib.Path(f"/proc/{pid}/cmdline").read_bytes().split(b"\0")
    except OSError:
        return str(pid)
    a = [x.decode() for x in argv if x]
    if "tools.cli" in a:
        i = a.index("tools.cli")
        sub = a[i + 1] if i + 1 < len(a) else "?"
        if sub == "firmware" and "--robot" in a:
            return f"firmware-{a[a.index('--robot') + 1]}"
        return sub
    return os.path.basename(a[0]) if a else str(pid)


def _run_sitl(out: pathlib.Path, extra: list[str], timeout_s: float) -> tuple[float, dict[str, list[tuple[float, float]]]]:
    """Run the launcher, sampling its children's CPU; return (wall s, {name: [(epoch, cpu_s)]})."""
    cmd = [PY, "-m", "tools.cli", "sitl", str(SCENARIO), "--out", str(out), "--no-figures", *extra]
    by_pid: dict[int, list[tuple[float, float]]] = {}
    names: dict[int, str] = {}
    t0 = time.monotonic()
    with open(out.parent / (out.name + ".launcher.log"), "wb") as log:
        proc = subprocess.Popen(cmd, cwd=ROOT, stdout=log, stderr=subprocess.STDOUT, start_new_session=True)
        try:
            while proc.poll() is None:
                if time.monotonic() - t0 > timeout_s:
                    os.killpg(proc.pid, signal.SIGTERM)   # the launcher stops its children on SIGTERM
                    proc.wait(30)
                    raise TimeoutError(f"sitl {' '.join(extra)} did not finish within {timeout_s:g} s")
                now = time.time()
                pids = [proc.pid] + _children(proc.pid)
                for pid in pids:
                    # named on every sample: right after fork a child still shows the launcher's argv
                    # (and an exiting child shows none): keep the last real name
                    nm = "launcher" if pid == proc.pid else _name(pid)
                    if pid not in names or nm not in (str(pid), "sitl"):
                        names[pid] = nm
                    c = _cpu_s(pid)
                    if c is not None:
                        by_pid.setdefault(pid, []).append((now, c))
                time.sleep(0.25)
        finally:
            if proc.poll() is None:
                os.killpg(proc.pid, signal.SIGKILL)
    wall = time.monotonic() - t0
    samples = {names[p]: v for p, v in by_pid.items()}
    if proc.returncode != 0:
        tail = (out.parent / (out.name + ".launcher.log")).read_text(errors="replace")[-2000:]
        raise RuntimeError(f"sitl {' '.join(extra)} failed (code {proc.returncode}):\n{tail}")
    return wall, samples


def _can_frames(mcap_path: pathlib.Path) -> dict[tuple[int, int], tuple[np.ndarray, np.ndarray]]:
    """{(node, command): (receive times (epoch s), 4-bit E2E counters)} of the Imu and MotorCommand
    frames on the raw ``/can/*`` topic, in receive order."""
    from tools.replay import logged_frames

    got: dict[tuple[int, int], list[tuple[float, int]]] = {}
    for t, frame in logged_frames(str(mcap_path)):   # timestamp_s, else the log time
        arb = frame.arbitration_id
        key = (arb >> NODE_SHIFT, arb & ((1 << NODE_SHIFT) - 1))
        if key[1] in (CMD_MOTOR, CMD_IMU) and len(frame.data) > 1:
            got.setdefault(key, []).append((t, frame.data[1] & 0x0F))
    out = {}
    for k, v in got.items():
        v.sort()
        out[k] = (np.array([t for t, _ in v]), np.array([c for _, c in v], dtype=np.int64))
    return out


def _consecutive(ctr: np.ndarray, t: np.ndarray) -> np.ndarray:
    """Mask over ``np.diff``: the two frames are consecutive sends (counter + 1 mod 16), i.e. the
    recorder lost nothing in between. A loss of 16k frames aliases to +1, so gaps of 16.5 periods
    or more are excluded too (an aliased loss is >= 17 periods)."""
    return ((np.diff(ctr) % 16) == 1) & (np.diff(t) < 16.5 * PERIOD)


def _telemetry(mcap_path: pathlib.Path) -> dict[str, np.ndarray]:
    """Per car: the firmware's own ``loop_period_s`` (telemetry rate; 0 before the second cycle)."""
    from mcap.reader import make_reader

    got: dict[str, list[float]] = {}
    with mcap_path.open("rb") as f:
        r = make_reader(f)
        topics = [ch.topic for ch in r.get_summary().channels.values()
                  if ch.topic.startswith("/robot/") and ch.topic.endswith("/telemetry")]
        for _s, ch, m in r.iter_messages(topics=topics):
            d = json.loads(m.data)
            fields = d.get("fields", d)
            lp = fields.get("loop_period_s")
            if lp:
                got.setdefault(ch.topic.split("/")[2], []).append(float(lp))
    return {k: np.array(v) for k, v in got.items()}


def _overruns(logs: pathlib.Path) -> dict[str, tuple[int, int]]:
    out = {}
    for p in sorted(logs.glob("firmware-*.log")):
        m = re.search(r"stopped at step (\d+) .*?overruns (\d+)", p.read_text(errors="replace"))
        if m:
            out[p.stem] = (int(m.group(2)), int(m.group(1)))
    return out


def _steal_s() -> list[float]:
    """Each CPU's steal time so far [s] (``/proc/stat``: time the host ran something else while this
    VM's vCPU was runnable); zeros where the kernel does not report it."""
    tick = os.sysconf("SC_CLK_TCK")
    with open("/proc/stat") as f:
        cpus = [ln.split() for ln in f if ln.startswith("cpu") and ln[3] != " "]
    return [int(c[8]) / tick if len(c) > 8 else 0.0 for c in cpus]


def _all_cars_gap(mc_times: list[np.ndarray], t_lo: float, t_hi: float) -> float:
    """Longest interval [s] in (t_lo, t_hi) in which no car sent a MotorCommand: every firmware
    paused together, which no one process's work causes (each firmware is its own process)."""
    t = np.sort(np.concatenate(mc_times))
    t = t[(t > t_lo) & (t < t_hi)]
    return float(np.diff(t).max()) if len(t) > 1 else float("nan")


def _cpu_share(samples: list[tuple[float, float]], t_lo: float, t_hi: float) -> float:
    win = [(t, c) for t, c in samples if t_lo <= t <= t_hi]
    if len(win) < 2:
        return float("nan")
    (ta, ca), (tb, cb) = win[0], win[-1]
    return 100.0 * (cb - ca) / (tb - ta) if tb > ta else float("nan")


def _realtime(tmp: pathlib.Path) -> list[Figure]:
    from tools.cmd_sitl import CONTROL_NICE, CONTROL_RT_PRIORITY, CONTROL_SLICE_US

    bare = _bare_loop(CONTROL_RT_PRIORITY, CONTROL_NICE, CONTROL_SLICE_US * 1e-6)  # the firmware's default
    out = tmp / "rt"
    steal0 = _steal_s()
    wall, samples = _run_sitl(out, ["--duration", repr(RT_SECONDS)], RT_SECONDS + 60.0)
    steal_ms = 1e3 * max((b - a for a, b in zip(steal0, _steal_s())), default=0.0)
    frames = _can_frames(out / "run.mcap")
    nodes = sorted({n for n, c in frames if c == CMD_MOTOR})
    t_first = min(frames[(n, CMD_IMU)][0][0] for n in nodes)
    t_last = max(frames[(n, CMD_MOTOR)][0][-1] for n in nodes)
    errs, lat, skipped, lost, sent = [], [], 0, 0, 0
    for n in nodes:
        (mc, mcc), (imu, _) = frames[(n, CMD_MOTOR)], frames[(n, CMD_IMU)]
        inner = (mc > t_first + 0.5) & (mc < t_last - 0.5)
        mc_i, mcc_i = mc[inner], mcc[inner]
        d = np.diff(mc_i)
        cons = _consecutive(mcc_i, mc_i)
        gap_frames = np.maximum(np.round(d / PERIOD) - 1, (np.diff(mcc_i) - 1) % 16)  # frames missing, estimate
        lost += int(gap_frames[~cons].sum())
        sent += len(mc_i)
        errs.append(np.abs(d[cons] - PERIOD))
        skipped += int((d[cons] > 1.5 * PERIOD).sum())
        # latency: an Imu frame to this car's next MotorCommand, only where the MotorCommand before
        # it and that one are consecutive sends (nothing lost in between)
        cons_all = np.concatenate([_consecutive(mcc, mc), [False]])
        im = imu[(imu > t_first + 0.5) & (imu < t_last - 0.5)]
        j = np.searchsorted(mc, im, side="right")
        ok = (j > 0) & (j < len(mc))
        ok[ok] = cons_all[j[ok] - 1]
        lat.append(mc[j[ok]] - im[ok])
    tel = _telemetry(out / "run.mcap")
    tel_err = np.abs(np.concatenate(list(tel.values())) - PERIOD) * 1e3 if tel else np.array([np.nan])
    err = np.concatenate(errs) * 1e3
    lat_ms = np.concatenate(lat) * 1e3
    bare_ms = bare * 1e3
    ovr = _overruns(out / "logs")
    tot_o, tot_s = sum(o for o, _ in ovr.values()), sum(s for _, s in ovr.values())
    share = 100.0 * tot_o / max(tot_s, 1)
    p99, bare99 = _pct(err, 99), _pct(bare_ms, 99)
    figs = [
        Figure(f"RT SITL 3 cars {RT_SECONDS:g} s: period error p50 (MotorCommand rx times)", _pct(err, 50), "ms",
               "bare 200 Hz sleep loop p50", _pct(bare_ms, 50)),
        Figure("RT SITL: period error p99", p99, "ms", "bare 200 Hz sleep loop p99", bare99, "<= 0.5", p99 <= 0.5),
        Figure("RT SITL: period error max", float(err.max()), "ms", "bare 200 Hz sleep loop max", float(bare_ms.max())),
        Figure(f"RT SITL: share of MotorCommand gaps > 7.5 ms ({skipped} of {len(err)})", 100.0 * skipped / len(err),
               "%"),
        Figure("RT SITL: firmware's own loop_period_s error p50 (telemetry, 1 in 4 cycles)", _pct(tel_err, 50), "ms",
               "bare 200 Hz sleep loop p50", _pct(bare_ms, 50)),
        Figure("RT SITL: firmware's own loop_period_s error p99", _pct(tel_err, 99), "ms",
               "bare 200 Hz sleep loop p99", bare99, "<= 0.5", _pct(tel_err, 99) <= 0.5),
        Figure("RT SITL: firmware's own loop_period_s error max", float(np.nanmax(tel_err)), "ms",
               "bare 200 Hz sleep loop max", float(bare_ms.max())),
        Figure(f"RT SITL: MotorCommand frames the recorder lost (counter/time gaps, ~{lost} of {lost + sent})", 100.0 * lost / max(lost + sent, 1), "%", target="0 (recorder keeps up)",
               ok=lost == 0),
        Figure("RT SITL: overrun share (firmware count / steps, "
               + ", ".join(f"{k[9:]} {o}/{s}" for k, (o, s) in ovr.items()) + ")", share, "%",
               target="<= 0.1", ok=share <= 0.1),
        Figure("RT SITL: Imu frame -> next MotorCommand latency p50", _pct(lat_ms, 50), "ms"),
        Figure("RT SITL: Imu frame -> next MotorCommand latency p99", _pct(lat_ms, 99), "ms",
               "one control period", PERIOD * 1e3),
        Figure(f"RT SITL: wall time of the whole run (launcher start to exit)", wall, "s",
               "simulated duration", RT_SECONDS),
        # context for the misses above: the machine's own pauses (docs/sitl.md, "Is this machine real-time enough?")
        Figure("RT SITL: longest time no car sent a MotorCommand (every firmware paused together)",
               1e3 * _all_cars_gap([frames[(n, CMD_MOTOR)][0] for n in nodes], t_first + 0.5, t_last - 0.5), "ms",
               "one control period", PERIOD * 1e3),
        Figure("RT SITL: host steal time during the run, busiest CPU (whole run)", steal_ms, "ms",
               "wall time of the run", 1e3 * wall),
    ]
    for name in sorted(samples):
        share = _cpu_share(samples[name], t_first + 1.0, t_last - 0.5)
        figs.append(Figure(f"RT SITL CPU {name} (stepping window; = {share / 100 * PERIOD * 1e3:.3g} ms per 5 ms cycle)",
                           share, "% of a core"))
    return figs


def _lockstep(tmp: pathlib.Path) -> list[Figure]:
    from tools import simulate
    from base.config import load_scenario

    out = tmp / "ls"
    wall, samples = _run_sitl(out, ["--lockstep", "--duration", repr(LOCKSTEP_SECONDS)], LOCKSTEP_SECONDS + 70.0)
    frames = _can_frames(out / "run.mcap")
    nodes = sorted({n for n, c in frames if c == CMD_MOTOR})
    t_first = min(frames[(n, CMD_IMU)][0][0] for n in nodes)
    t_last = max(frames[(n, CMD_MOTOR)][0][-1] for n in nodes)
    span = t_last - t_first
    xrt = LOCKSTEP_SECONDS / span
    sc = load_scenario(str(SCENARIO)).with_overrides(LOCKSTEP_SECONDS)
    simulate.run_simulation(sc.with_overrides(1.0), record=True)  # warm-up
    t0 = time.perf_counter()
    simulate.run_simulation(sc, record=True)
    sim_s = time.perf_counter() - t0
    t0 = time.perf_counter()
    subprocess.run([PY, "-m", "tools.cli", "sim", str(SCENARIO), "--out", str(tmp / "sim"), "--duration",
                    repr(LOCKSTEP_SECONDS), "--no-figures", "--quiet"], cwd=ROOT, check=True, capture_output=True,
                   timeout=60)
    cli_s = time.perf_counter() - t0
    steps_per_s = LOCKSTEP_SECONDS / PERIOD / span
    cpu = []
    for name in sorted(samples):
        share = _cpu_share(samples[name], t_first + 0.5, t_last)   # % of a core while stepping
        cpu.append(Figure(f"lockstep CPU per step: {name}", share / 100.0 / steps_per_s * 1e3, "ms CPU/step"))
    total = sum(f.value for f in cpu if f.value == f.value)
    cpu.append(Figure("lockstep CPU per step: all processes", total, "ms CPU/step",
                      "wall per step", 1e3 / steps_per_s))
    return [
        Figure(f"lockstep SITL 3 cars {LOCKSTEP_SECONDS:g} s (stepping only)", xrt, "x real time",
               "run_simulation in-process, record=True", LOCKSTEP_SECONDS / sim_s, ">= 5", xrt >= 5),
        Figure("lockstep SITL (stepping only)", xrt, "x real time", "`dualbeacon sim --no-figures` command wall",
               LOCKSTEP_SECONDS / cli_s),
        Figure("lockstep SITL: whole command incl. start-up", LOCKSTEP_SECONDS / wall, "x real time"),
        *cpu,
    ]


def run() -> list[Figure]:
    try:
        from hal import netns

        netns.enter_private_netns()
    except Exception as exc:  # noqa: BLE001 - any failure means: skip, and say why
        return [Figure(f"SITL skipped: no private network namespace ({exc})", float("nan"), "-")]
    tmp = pathlib.Path(tempfile.mkdtemp(prefix="bench-sitl-"))
    figs: list[Figure] = []
    try:
        for part in (_realtime, _lockstep):
            try:
                figs.extend(part(tmp))
            except Exception as exc:  # noqa: BLE001 - report and go on with the next part
                figs.append(Figure(f"SITL {part.__name__[1:]} failed: {str(exc)[:300]}", float("nan"), "-"))
    finally:
        if not os.environ.get("BENCH_KEEP"):
            shutil.rmtree(tmp, ignore_errors=True)
        else:
            print(f"bench_sitl: kept {tmp}", flush=True)
    return figs


if __name__ == "__main__":
    from tools.bench import print_table

    print_table(run())
