"""Runner of the real-vcan0 suite: the steps ``bus``, ``sitl`` and ``safety``.

Runs inside the QEMU guest (started by ``stage2.sh``) or directly on a host
whose own kernel has ``vcan0``. It needs only the standard library to start;
each step imports the project's dependencies itself. Every step's outcome is
written to ``RESULTS/results.json`` as soon as the step ends (so a guest killed
at its timeout still leaves the steps it finished), and printed to stdout as a
``VCAN-STEP {json}`` line for the serial log.

Steps
-----
setup
    imports of the project's dependencies and a python-can ``socketcan``
    round trip on ``vcan0`` (always run).
bus
    ``pytest tests/test_bus_suite.py -m socketcan``.
sitl
    lockstep ``dualbeacon sitl ... --bus socketcan:vcan0`` with
    ``candump -L vcan0`` recording it; ``cantools decode`` of the capture with
    ``hal/protocol.dbc``; the trajectories compared with ``dualbeacon sim``.
safety
    ``pytest tests/test_vcan_safety.py -m socketcan`` (bad CRC injected with
    ``cansend``, bus errors reaching the HAL).
"""
from __future__ import annotations

import argparse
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
import traceback
import xml.etree.ElementTree as ET
from typing import Any, Callable

CHANNEL = "vcan0"
STEP_NAMES = ("bus", "safety", "sitl")
#: the steps that are pytest files (run in one pytest process)
PYTEST_FILES = {"bus": "tests/test_bus_suite.py", "safety": "tests/test_vcan_safety.py"}
#: default budget of each step, seconds (the whole guest run must fit in 5 min of CI)
STEP_BUDGET_S = {"setup": 60.0, "bus": 120.0, "sitl": 180.0, "safety": 90.0}
DEFAULT_SCENARIO = "scenarios/paper/first_order_undirected.yaml"
X_TOLERANCE_M = 1e-6
#: a step is not started with less than this left of the run's budget, s
MIN_STEP_S = 20.0
STATE_TOPIC = re.compile(r"/plant/([^/]+)/state")


class Runner:
    """Runs the steps and records their results.

    Parameters
    ----------
    checkout : pathlib.Path
        The project's checkout (read-only in the guest).
    python : str
        The Python of the checkout's virtual environment.
    results : pathlib.Path
        Writable directory for ``results.json``, logs and the capture.
    config : dict
        ``only`` (list of step names), ``deadline_s`` (budget of the whole run
        from now, seconds), ``scenario``, ``duration_s``, ``sim_ref`` (a
        directory holding the reference ``dualbeacon sim`` run, or None).
    """

    def __init__(self, checkout: pathlib.Path, python: str, results: pathlib.Path, config: dict) -> None:
        self.checkout = checkout
        self.python = python
        self.results = results
        self.config = config
        self.t0 = time.monotonic()
        budget = float(config.get("deadline_s", 270.0))
        up = _uptime_s() if config.get("deadline_is_uptime") else None
        # In the guest the deadline counts from boot (the host kills QEMU --timeout after starting it).
        self.deadline = self.t0 + (budget - up if up is not None else budget)
        self.scratch = pathlib.Path(tempfile.mkdtemp(prefix="dualbeacon-vcan-"))
        self.steps: list[dict[str, Any]] = []
        #: what the setup step imports. Not numba (6-20 s under TCG): the sitl step's
        #: processes import it anyway, with NUMBA_CACHE_DIR on a tmpfs.
        self.imports: tuple[str, ...] = tuple(config.get("imports") or
                                              ("numpy", "can", "cantools", "zenoh", "mcap", "yaml"))
        self.env = dict(os.environ)
        for key, value in {
            "PYTHONDONTWRITEBYTECODE": "1",
            "PYTHONUNBUFFERED": "1",
            "NUMBA_CACHE_DIR": str(self.scratch / "numba-cache"),
            "MPLBACKEND": "Agg",
            "HYPOTHESIS_STORAGE_DIRECTORY": str(self.scratch / "hypothesis"),
            # vcan0 lives in this network namespace: the test session must stay in it.
            "DUALBEACON_TEST_NO_NETNS": "1",
        }.items():
            self.env.setdefault(key, value)
        seed = config.get("numba_cache")
        if seed and pathlib.Path(seed).is_dir():
            # The host's reference sim compiled the jitted code for a generic CPU: start from a copy.
            shutil.copytree(seed, self.scratch / "numba-cache", dirs_exist_ok=True)
            self.env["NUMBA_CACHE_DIR"] = str(self.scratch / "numba-cache")
            self.env["NUMBA_CPU_NAME"] = "generic"
        self.env["PYTHONPATH"] = os.pathsep.join(
            p for p in (str(checkout), self.env.get("PYTHONPATH", "")) if p
        )

    # -- bookkeeping -------------------------------------------------------
    def remaining(self, step: str) -> float:
        """Seconds this step may use: its own budget, cut to the run's deadline."""
        return max(5.0, min(STEP_BUDGET_S.get(step, 60.0), self.deadline - time.monotonic()))

    def record(self, name: str, ok: bool, detail: str, seconds: float, **extra: Any) -> None:
        entry = {"name": name, "ok": bool(ok), "detail": detail, "seconds": round(seconds, 2), **extra}
        self.steps.append(entry)
        print("VCAN-STEP " + json.dumps(entry), flush=True)
        self.write(finished=False)

    def write(self, finished: bool) -> None:
        doc = {
            "version": 1,
            "finished": finished,
            "kernel": os.uname().release,
            "in_guest": os.environ.get("DUALBEACON_VCAN_GUEST") == "1",
            "uptime_s": _uptime_s(),
            "runner_s": round(time.monotonic() - self.t0, 2),
            "steps": self.steps,
        }
        tmp = self.results / "results.json.tmp"
        tmp.write_text(json.dumps(doc, indent=2))
        os.replace(tmp, self.results / "results.json")

    def out_of_time(self, name: str) -> bool:
        """Record ``name`` as failed, not started, when the run's time budget is (nearly) used up."""
        left = self.deadline - time.monotonic()
        if left >= MIN_STEP_S:
            return False
        self.record(name, False, f"not started: only {max(0.0, left):.0f} s of the run's time budget left "
                                 f"(raise --timeout, or run it alone with --only {name})", 0.0)
        return True

    def run_step(self, name: str, fn: Callable[[], tuple[bool, str, dict]]) -> None:
        if self.out_of_time(name):
            return
        print(f"VCAN-STEP-START {name} at {_uptime_s()} s", flush=True)
        t = time.monotonic()
        try:
            ok, detail, extra = fn()
        except Exception as exc:  # a broken step is a failed step, never a crash of the runner
            ok, detail, extra = False, f"{type(exc).__name__}: {exc}", {}
            (self.results / f"{name}.traceback.txt").write_text(traceback.format_exc())
        self.record(name, ok, detail, time.monotonic() - t, **extra)

    def cmd(self, *args: str) -> list[str]:
        """A ``dualbeacon`` command line run with the checkout's Python."""
        return [self.python, "-m", "tools.cli", *args]

    def run(self, argv: list[str], log: str, timeout: float, stdin: Any = None,
            stderr_log: str | None = None) -> tuple[int | None, str]:
        """Run a command with output to ``RESULTS/<log>``; returns (rc or None on timeout, output).

        With ``stderr_log``, stderr goes to that file instead (for parsed output).
        """
        path = self.results / log
        with open(path, "w") as out, open(self.results / stderr_log if stderr_log else os.devnull, "w") as err:
            out.write("$ " + " ".join(argv) + "\n")
            out.flush()
            proc = subprocess.Popen(argv, cwd=self.checkout, env=self.env, stdout=out,
                                    stderr=err if stderr_log else subprocess.STDOUT, stdin=stdin,
                                    start_new_session=True)
            try:
                rc: int | None = proc.wait(timeout=timeout)
            except subprocess.TimeoutExpired:
                _kill_group(proc)
                rc = None
        return rc, path.read_text(errors="replace")

    # -- steps -------------------------------------------------------------
    def step_setup(self) -> tuple[bool, str, dict]:
        t = time.monotonic()
        code = (
            "import importlib, time, json\n"
            "out = {}\n"
            f"for m in {self.imports!r}:\n"
            "    t = time.monotonic()\n"
            "    try:\n"
            "        importlib.import_module(m); out[m] = round(time.monotonic() - t, 2)\n"
            "    except ImportError as e:\n"
            "        out[m] = 'missing: %s' % e\n"
            "import can\n"
            "t = time.monotonic()\n"
            "a = can.Bus(interface='socketcan', channel='vcan0', receive_own_messages=False)\n"
            "b = can.Bus(interface='socketcan', channel='vcan0')\n"
            "n = 200\n"
            "for i in range(n):\n"
            "    a.send(can.Message(arbitration_id=0x7FF, data=bytes([i % 256]), is_extended_id=False))\n"
            "    m = b.recv(timeout=2.0)\n"
            "    assert m is not None and m.data[0] == i % 256, ('lost frame', i, m)\n"
            "a.shutdown(); b.shutdown()\n"
            "out['roundtrips_per_s'] = round(n / (time.monotonic() - t))\n"
            "print('VCAN-SETUP ' + json.dumps(out))\n"
        )
        rc, text = self.run([self.python, "-c", code], "setup.log", self.remaining("setup"))
        lines = [ln for ln in text.splitlines() if ln.startswith("VCAN-SETUP ")]
        info = json.loads(lines[-1].split(" ", 1)[1]) if lines else {}
        missing = [m for m, v in info.items() if isinstance(v, str) and m != "numba"]
        if rc != 0 or not lines or missing:
            why = "timed out" if rc is None else f"exit {rc}"
            return False, f"imports / socketcan round trip failed ({why}): {_tail(text, 3)}", {"info": info}
        detail = (f"imports ok ({', '.join(f'{m} {v}s' for m, v in info.items() if m != 'roundtrips_per_s')}); "
                  f"{info['roundtrips_per_s']} socketcan round trips/s on {CHANNEL}")
        return True, detail, {"info": info, "wall_s": round(time.monotonic() - t, 2)}

    def pytest_steps(self, names: list[str]) -> None:
        """The pytest steps (``bus``, ``safety``): one pytest process for all, one result per step.

        One process saves a Python + pytest + HAL start-up (10-20 s under TCG).
        A step fails when its file is missing, nothing was collected, a test
        failed, or a test **skipped** (on a real vcan0 a skip would be silent).
        """
        present = []
        for name in names:
            if self.out_of_time(name):
                continue
            if (self.checkout / PYTEST_FILES[name]).exists():
                present.append(name)
            else:
                self.record(name, False, f"{PYTEST_FILES[name]} missing", 0.0)
        if not present:
            return
        junit = self.results / "pytest-junit.xml"
        budget = min(sum(STEP_BUDGET_S[n] for n in present), max(5.0, self.deadline - time.monotonic()))
        # no:hypothesispytest: the plugin imports all of hypothesis (1 s here, 30 s+ under TCG);
        # @given still works without it, and HYPOTHESIS_STORAGE_DIRECTORY keeps its database in scratch.
        argv = [self.python, "-m", "pytest", "-p", "no:cacheprovider", "-p", "no:hypothesispytest",
                *(str(self.checkout / PYTEST_FILES[n]) for n in present),
                "-m", "socketcan", "-q", "-rA", f"--junitxml={junit}", f"--timeout={int(budget)}"]
        for name in present:
            print(f"VCAN-STEP-START {name} at {_uptime_s()} s", flush=True)
        t = time.monotonic()
        rc, text = self.run(argv, "pytest.log", budget + 10)
        wall = time.monotonic() - t
        summary = _tail([ln for ln in text.splitlines() if ln.strip()], 1)
        shared = f" (one pytest run for {'+'.join(present)}: {wall:.1f} s; log pytest.log)" if len(present) > 1 else ""
        for name in present:
            stem = pathlib.Path(PYTEST_FILES[name]).stem
            c = _junit_counts(junit, stem)
            if rc is None:
                ok, detail = False, f"pytest killed after {budget:.0f} s: {summary}"
            elif c.get("tests", 0) == 0:
                ok, detail = False, f"no socketcan tests collected in {PYTEST_FILES[name]} (pytest exit {rc}: {summary})"
            elif c["failures"] or c["errors"]:
                ok, detail = False, f"{c['failures'] + c['errors']} of {c['tests']} failed: {', '.join(c['failed'][:4])}"
            elif c["skipped"]:
                reasons = "; ".join(c["skip_reasons"][:3])
                ok, detail = False, f"{c['skipped']} socketcan tests skipped on a real {CHANNEL}: {reasons}"
            else:
                ok, detail = True, f"{c['passed']} passed on {CHANNEL}"
            self.record(name, ok, detail + shared, c.get("time_s", wall), counts=c)

    def step_sitl(self) -> tuple[bool, str, dict]:
        scenario = self.checkout / self.config.get("scenario", DEFAULT_SCENARIO)
        duration = float(self.config.get("duration_s", 10.0))
        if not scenario.exists():
            return False, f"scenario {scenario} missing", {}
        dbc = self.checkout / "hal" / "protocol.dbc"
        if not dbc.exists():
            return False, "hal/protocol.dbc missing", {}
        out = self.results / "sitl"  # kept with the results (logs/ of every process) for debugging
        capture = self.results / "capture.log"
        extra: dict[str, Any] = {"scenario": str(scenario.relative_to(self.checkout)), "duration_s": duration}

        # candump -L records every frame of the run, from before the first one.
        with open(capture, "w") as cap:
            dump = subprocess.Popen(["candump", "-L", CHANNEL], stdout=cap, stderr=subprocess.PIPE,
                                    start_new_session=True)
        time.sleep(0.5)
        if dump.poll() is not None:
            return False, f"candump -L {CHANNEL} exited {dump.returncode}: {dump.stderr.read().decode()[-200:]}", extra
        t = time.monotonic()
        # --no-figures: not checked here, and minutes under TCG. --spawn fork: one interpreter start-up
        # and import for all six processes (about a minute each under TCG). --ready-timeout: slack for
        # the start-up handshake on the emulated CPU.
        argv = self.cmd("sitl", str(scenario), "--out", str(out), "--lockstep", "--bus", f"socketcan:{CHANNEL}",
                        "--duration", f"{duration:g}", "--no-figures", "--spawn", "fork", "--ready-timeout", "150",
                        "--lockstep-timeout", "60")
        budget = self.remaining("sitl")
        rc, text = self.run(argv, "sitl.log", budget)
        extra["sitl_s"] = round(time.monotonic() - t, 2)
        time.sleep(0.3)
        dump.send_signal(signal.SIGINT)
        try:
            dump.wait(timeout=5)
        except subprocess.TimeoutExpired:
            _kill_group(dump)
        if rc != 0:
            why = f"killed at its time budget of {budget:.0f} s" if rc is None else f"exit {rc}"
            detail = f"dualbeacon sitl --lockstep --bus socketcan:{CHANNEL} failed ({why}): {_tail(text, 2)}"
            if capture.stat().st_size and self.deadline - time.monotonic() > 40:
                _ok, detail_dec, dec = self.decode_capture(capture, dbc)  # what the partial run put on the bus
                extra.update(dec)
                detail += f"; its partial capture: {detail_dec}"
            return False, detail, extra

        t = time.monotonic()
        ok_dec, detail_dec, dec = self.decode_capture(capture, dbc)
        extra.update(dec)
        extra["decode_s"] = round(time.monotonic() - t, 2)
        t = time.monotonic()

        ref = self.config.get("sim_ref")
        if ref and (pathlib.Path(ref) / "run.mcap").exists():
            sim_mcap = pathlib.Path(ref) / "run.mcap"
            extra["sim_ran_on"] = "host"
        else:
            t = time.monotonic()
            sim_out = self.results / "sim-here"
            rc, text = self.run(self.cmd("sim", str(scenario), "--out", str(sim_out), "--duration", f"{duration:g}",
                                         "--no-figures", "--quiet"),
                                "sim.log", max(5.0, self.deadline - time.monotonic()))
            extra["sim_s"] = round(time.monotonic() - t, 2)
            extra["sim_ran_on"] = "here"
            if rc != 0:
                return False, f"{detail_dec}; dualbeacon sim failed (exit {rc}): {_tail(text, 2)}", extra
            sim_mcap = sim_out / "run.mcap"
        ok_cmp, detail_cmp, cmp_ = compare_trajectories(out / "run.mcap", sim_mcap)
        extra.update(cmp_)
        ok_conv, detail_conv, conv = formation_convergence(out / "run.mcap", scenario,
                                                           float(self.config.get("converge_ratio", 0.5)))
        extra.update(conv)
        extra["compare_s"] = round(time.monotonic() - t, 2)
        return ok_dec and ok_cmp and ok_conv, f"{detail_dec}; {detail_cmp}; {detail_conv}", extra

    def decode_capture(self, capture: pathlib.Path, dbc: pathlib.Path) -> tuple[bool, str, dict]:
        """``cantools decode -m 0x1f`` the candump capture; count what did not decode.

        The DBC lists each message at node 0 (``arbitration_id = node_id << 5 |
        command``), so ids are matched on their command bits, as the DBC's own
        comment says; the node id must be 1..63 and the id 11-bit.
        """
        import cantools  # the project's venv

        mask, shift = _id_layout()
        db = cantools.database.load_file(str(dbc), frame_id_mask=mask)
        names = {m.name for m in db.messages}
        commands = {m.frame_id & mask for m in db.messages}
        with open(capture) as cap:
            rc, text = self.run([self.python, "-m", "cantools", "decode", "-s", "-m", hex(mask), str(dbc)],
                                "decoded.log", max(10.0, self.deadline - time.monotonic()), stdin=cap,
                                stderr_log="decoded.stderr.log")
        lines = [ln for ln in text.splitlines()[1:] if ln.strip()]
        frame_re = re.compile(r"^\(\d+\.\d+\)\s+\S+\s+([0-9A-Fa-f]+)#")
        decoded_re = re.compile(r" :: (\w+)\(")
        bad, seen_ids, foreign, examples = 0, set(), set(), []
        for ln in lines:
            m = frame_re.match(ln)
            d = decoded_re.search(ln)
            arb = int(m.group(1), 16) if m else None
            in_protocol = (arb is not None and len(m.group(1)) <= 3 and arb <= 0x7FF
                           and (arb & mask) in commands and 1 <= arb >> shift <= 63)
            if arb is not None:
                seen_ids.add(arb)
                if not in_protocol:
                    foreign.add(arb)
            if not (in_protocol and d and d.group(1) in names):
                bad += 1
                if len(examples) < 3:
                    examples.append(ln[:120])
        nodes = sorted({i >> shift for i in seen_ids})
        info = {"frames": len(lines), "undecodable": bad, "frame_ids": len(seen_ids),
                "foreign_ids": [hex(i) for i in sorted(foreign)], "node_ids": nodes}
        if rc != 0:
            err = (self.results / "decoded.stderr.log").read_text(errors="replace")
            return False, f"cantools decode exit {rc}: {_tail(err or text, 1)}", info
        if not lines:
            return False, f"candump captured 0 frames on {CHANNEL}", info
        if bad or foreign:
            return False, (f"{bad} of {len(lines)} frames undecodable, foreign ids {info['foreign_ids']}: "
                           f"{examples}"), info
        if len(nodes) < 2:
            return False, f"all {len(lines)} frames from one node id {nodes}: cars do not share the bus", info
        return True, (f"candump {len(lines)} frames, {len(seen_ids)} ids, node ids {nodes}, "
                      f"0 undecodable (cantools decode -m {hex(mask)})"), info


def _id_layout() -> tuple[int, int]:
    """(command mask, node shift) of the protocol's ids, from ``hal.codec`` (0x1F, 5 by the DBC's comment)."""
    try:
        from hal import codec

        return codec.COMMAND_MASK, codec.NODE_SHIFT
    except Exception:
        return 0x1F, 5


def read_x(path: pathlib.Path) -> dict[str, dict[int, float]]:
    """``x_m`` of every ``/plant/<id>/state`` message of an MCAP file, by car id and time (ns).

    The time is the message's own ``timestamp_s`` (simulated time, in both ``sim`` and
    lockstep SITL), rounded to the microsecond; the MCAP log time only when a message
    has none. (A SITL recorder logs at wall-clock receive time, ``sim`` at simulated
    time, so the log times of the two runs never match.)
    """
    from mcap.reader import make_reader

    out: dict[str, dict[int, float]] = {}
    with open(path, "rb") as f:
        for _schema, channel, message in make_reader(f).iter_messages():
            m = STATE_TOPIC.fullmatch(channel.topic)
            if m:
                doc = json.loads(message.data)
                ts = doc.get("timestamp_s")
                key = round(float(ts) * 1e6) * 1000 if ts is not None else message.log_time
                out.setdefault(m.group(1), {})[key] = float(doc["x_m"])
    return out


def compare_trajectories(sitl: pathlib.Path, sim: pathlib.Path) -> tuple[bool, str, dict]:
    """Compare ``x_m`` of the two runs at equal simulated times (tolerance :data:`X_TOLERANCE_M`)."""
    for p in (sitl, sim):
        if not p.exists():
            return False, f"{p} missing", {}
    a, b = read_x(sitl), read_x(sim)
    info: dict[str, Any] = {"cars": sorted(a), "sim_cars": sorted(b)}
    if not a or not b:
        return False, f"no /plant/<id>/state messages (sitl {len(a)} cars, sim {len(b)} cars)", info
    if set(a) != set(b):
        return False, f"different cars: sitl {sorted(a)} vs sim {sorted(b)}", info
    worst, common_min, shortest = 0.0, None, None
    x_first_last = {}
    for car in sorted(a):
        common = sorted(set(a[car]) & set(b[car]))
        n_short = min(len(a[car]), len(b[car]))
        common_min = len(common) if common_min is None else min(common_min, len(common))
        shortest = n_short if shortest is None else min(shortest, n_short)
        if len(common) < max(1, int(0.95 * n_short)):
            return False, (f"car {car}: only {len(common)} equal timestamps of {len(a[car])} (sitl) and "
                           f"{len(b[car])} (sim)"), info
        worst = max(worst, max(abs(a[car][t] - b[car][t]) for t in common))
        x_first_last[car] = [round(a[car][common[0]], 4), round(a[car][common[-1]], 4)]
    info.update({"max_abs_dx_m": worst, "samples_compared": common_min, "x_first_last_m": x_first_last})
    if worst > X_TOLERANCE_M:
        return False, f"trajectories differ: max |x_sitl - x_sim| = {worst:.3g} m > {X_TOLERANCE_M:g} m", info
    return True, (f"SITL = sim: {len(a)} cars, {common_min} samples each, max |dx| = {worst:.2g} m; "
                  f"x first->last {x_first_last}"), info


def formation_convergence(run: pathlib.Path, scenario: pathlib.Path, ratio: float) -> tuple[bool, str, dict]:
    """Does the formation converge? Spread of ``x_m - offset`` over the cars, first vs last sample.

    Passes when the final spread is at most ``ratio`` times the initial one
    (the SITL run is short under TCG: it must show the formation converging,
    not finish converging).
    """
    import yaml

    if not run.exists():
        return False, f"{run} missing", {}
    robots = yaml.safe_load(scenario.read_text()).get("robots", [])
    offsets = {str(r["id"]): float(r.get("offset", 0.0)) for r in robots}
    x = read_x(run)
    cars = [c for c in offsets if c in x]
    if len(cars) < 2:
        return False, f"need 2+ cars with both an offset and a trajectory, got {cars}", {}
    times = sorted(set.intersection(*(set(x[c]) for c in cars)))
    if not times:
        return False, "the cars' state messages share no log time", {}

    def spread(t: int) -> float:
        e = [x[c][t] - offsets[c] for c in cars]
        return max(e) - min(e)

    first, last = spread(times[0]), spread(times[-1])
    info = {"formation_spread_m": [round(first, 4), round(last, 4)], "converge_ratio": ratio}
    what = (f"formation spread {first:.3f} m -> {last:.3f} m over {(times[-1] - times[0]) / 1e9:.1f} s "
            f"(must shrink to <= {ratio:g}x)")
    if first > 1e-9 and last > ratio * first:
        return False, "formation did not converge: " + what, info
    return True, "formation converges: " + what, info


def _junit_counts(path: pathlib.Path, stem: str | None = None) -> dict[str, Any]:
    """Outcome counts of a pytest junit file, for the test cases of module ``stem`` (all when None)."""
    try:
        root = ET.parse(path).getroot()
    except (OSError, ET.ParseError):
        return {}
    c: dict[str, Any] = {"tests": 0, "failures": 0, "errors": 0, "skipped": 0, "passed": 0, "time_s": 0.0,
                         "failed": [], "skip_reasons": []}
    for case in root.iter("testcase"):
        if stem is not None and stem not in case.get("classname", "").split("."):
            continue
        c["tests"] += 1
        c["time_s"] += float(case.get("time", 0) or 0)
        if case.find("failure") is not None:
            c["failures"] += 1
            c["failed"].append(case.get("name", "?"))
        elif case.find("error") is not None:
            c["errors"] += 1
            c["failed"].append(case.get("name", "?"))
        elif case.find("skipped") is not None:
            c["skipped"] += 1
            c["skip_reasons"].append(case.find("skipped").get("message", ""))
        else:
            c["passed"] += 1
    c["time_s"] = round(c["time_s"], 2)
    return c


def _tail(text: str | list[str], n: int) -> str:
    lines = text.splitlines() if isinstance(text, str) else text
    lines = [ln.strip() for ln in lines if ln.strip()]
    return " | ".join(lines[-n:])[-400:]


def _uptime_s() -> float | None:
    try:
        return float(open("/proc/uptime").read().split()[0])
    except OSError:
        return None


def _kill_group(proc: subprocess.Popen) -> None:
    try:
        os.killpg(proc.pid, signal.SIGKILL)
    except OSError:
        pass
    proc.wait()


def main(argv: list[str] | None = None) -> int:
    p = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    p.add_argument("--mode", choices=("smoke", "test"), default="test")
    p.add_argument("--results", type=pathlib.Path, required=True)
    p.add_argument("--checkout", type=pathlib.Path, default=pathlib.Path(__file__).resolve().parents[2])
    p.add_argument("--python", default=sys.executable)
    args = p.parse_args(argv)
    cfg_path = args.results / "config.json"
    config = json.loads(cfg_path.read_text()) if cfg_path.exists() else {}
    runner = Runner(args.checkout, args.python, args.results, config)
    try:
        runner.run_step("setup", runner.step_setup)
        if args.mode == "test":
            only = config.get("only") or STEP_NAMES
            tests = [n for n in STEP_NAMES if n in only and n in PYTEST_FILES]
            if tests:
                runner.pytest_steps(tests)
            if "sitl" in only:
                runner.run_step("sitl", runner.step_sitl)
    finally:
        runner.write(finished=True)
        shutil.rmtree(runner.scratch, ignore_errors=True)
    ok = all(s["ok"] for s in runner.steps)
    print(f"VCAN-DONE {'ok' if ok else 'FAILED'} at {_uptime_s()} s", flush=True)
    return 0 if ok else 1


if __name__ == "__main__":
    sys.exit(main())
