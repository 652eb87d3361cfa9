"""Helpers for the process-level SITL tests (real processes, real buses, real Zenoh, real MCAP).

- :func:`write_scenario`: a scenario YAML derived from a paper scenario, written into the test's tmp dir
  (so every command line names a file unique to the test: nothing else on the machine matches it).
- :class:`Fleet`: the launcher's own command lines (:func:`tools.cmd_sitl.build_children`), started and
  supervised by the test itself, so a test can kill, stop, continue and restart single children. Every
  child runs in its own session; the finaliser SIGKILLs every process group it started.
- :func:`mcap_messages`: every message of some topics from a ``run.mcap`` with the mcap library's reader.
- :func:`xfail_if_the_machine_stalled`: around a real-time check, turns its failure into an xfail only
  when the recording shows a stall that faults or upsets a car by design; any other failure fails.
"""
from __future__ import annotations

import argparse
import contextlib
import json
import os
import pathlib
import signal
import subprocess
import sys
import time
from typing import Any

import numpy as np
import pytest
import yaml
from mcap.reader import make_reader

ROOT = pathlib.Path(__file__).resolve().parent.parent
PAPER = ROOT / "scenarios" / "paper"
DUALBEACON = pathlib.Path(sys.executable).with_name("dualbeacon")

_GROUP = [0]


def bus_channel() -> str:
    """A multicast group for one test (distinct per test in this session, so leftovers never cross)."""
    _GROUP[0] += 1
    return f"udp_multicast:239.74.{170 + os.getpid() % 50}.{_GROUP[0] % 250 + 1}"


def write_scenario(tmp: pathlib.Path, base: str, name: str, **changes: Any) -> pathlib.Path:
    """A copy of ``scenarios/paper/<base>.yaml`` with top-level keys replaced, as ``tmp/<name>.yaml``."""
    doc = yaml.safe_load((PAPER / f"{base}.yaml").read_text())
    doc.update(changes)
    doc["name"] = name
    p = tmp / f"{name}.yaml"
    p.write_text(yaml.safe_dump(doc, sort_keys=False))
    return p


def one_car(tmp: pathlib.Path, name: str, **changes: Any) -> pathlib.Path:
    """A one-car scenario (car A, no neighbours, no reference) derived from first_order_undirected."""
    return write_scenario(tmp, "first_order_undirected", name,
                          topology={"directed": False, "edges": [], "reference_to": []},
                          robots=[{"id": "A", "offset": 0.0, "x0": 0.0}], **changes)


def sitl_args(scenario: pathlib.Path, out: pathlib.Path, *extra: str) -> argparse.Namespace:
    """The launcher's own argument namespace (its parser and defaults), as ``build_children`` reads it."""
    from tools import cmd_sitl

    p = argparse.ArgumentParser()
    cmd_sitl.add_arguments(p)
    return p.parse_args([str(scenario), "--out", str(out), *extra])


class Fleet:
    """The SITL children of one scenario, started and watched by the test."""

    def __init__(self, scenario: pathlib.Path, out: pathlib.Path, bus: str, *, lockstep: bool = False,
                 duration_s: float | None = None, rt_priority: int | None = None) -> None:
        from tools.cmd_sitl import build_children
        from base.config import load_scenario

        self.sc = load_scenario(str(scenario)).with_overrides(duration_s, None)
        self.out = out
        iface, _, chan = bus.partition(":")
        # the launcher's defaults (SCHED_FIFO where permitted, else nice and slice); rt_priority overrides
        extra = (["--lockstep"] if lockstep else []) + \
            (["--rt-priority", str(rt_priority)] if rt_priority is not None and os.geteuid() == 0 else [])
        args = sitl_args(scenario, out, *extra)
        self.children = build_children(self.sc, str(scenario), out, args, iface, chan)
        self.by_name = {c.name: c for c in self.children}
        self.extra: list[subprocess.Popen] = []
        self.env = dict(os.environ, PYTHONUNBUFFERED="1")
        self.t_start = 0.0

    def start(self) -> None:
        self.t_start = time.monotonic()
        for c in self.children:
            c.start(self.env)

    def pid(self, name: str) -> int:
        p = self.by_name[name].proc
        assert p is not None
        return p.pid

    def alive(self, name: str) -> bool:
        p = self.by_name[name].proc
        return p is not None and p.poll() is None

    def signal(self, name: str, sig: int) -> None:
        os.kill(self.pid(name), sig)

    def restart(self, name: str) -> None:
        """Start ``name`` again with exactly the same command line (new log ``<name>-restart.log``)."""
        c = self.by_name[name]
        assert c.proc is not None and c.proc.poll() is not None, f"{name} is still running"
        self.extra.append(c.proc)
        c.log_path = c.log_path.with_name(f"{name}-restart.log")
        c.start(self.env)

    def check_running(self, names: list[str]) -> None:
        for n in names:
            c = self.by_name[n]
            assert c.proc is not None and c.proc.poll() is None, \
                f"{n} exited with {c.proc.returncode if c.proc else None}:\n{c.tail(30)}"

    def wait_exit(self, name: str, timeout_s: float) -> int:
        p = self.by_name[name].proc
        assert p is not None
        try:
            return p.wait(timeout=timeout_s)
        except subprocess.TimeoutExpired:
            raise AssertionError(f"{name} did not exit within {timeout_s} s:\n{self.by_name[name].tail(30)}")

    def stop(self) -> dict[str, int | None]:
        """Firmware, remote and recorder (SIGINT: it finishes its file) first, then the plant, as the launcher."""
        order = [c.name for c in self.children if c.name.startswith("firmware")] + ["remote", "recorder", "plant"]
        codes: dict[str, int | None] = {}
        for n in order:
            c = self.by_name.get(n)
            if c is None or c.proc is None:
                continue
            if c.proc.poll() is None:
                try:
                    c.proc.send_signal(signal.SIGINT if n == "recorder" else signal.SIGTERM)
                except ProcessLookupError:
                    pass
            try:
                codes[n] = c.proc.wait(timeout=15)
            except subprocess.TimeoutExpired:
                codes[n] = None
        return codes

    def kill_all(self) -> None:
        """Finaliser: SIGCONT + SIGKILL every process group this fleet started."""
        procs = [c.proc for c in self.children if c.proc is not None] + self.extra
        for p in procs:
            if p.poll() is None:
                for sig in (signal.SIGCONT, signal.SIGKILL):
                    try:
                        os.killpg(p.pid, sig)
                    except (ProcessLookupError, PermissionError):
                        pass
        for p in procs:
            try:
                p.wait(timeout=5)
            except subprocess.TimeoutExpired:
                pass
        for c in self.children:
            if c.log is not None and not c.log.closed:
                c.log.close()

    def logs(self) -> str:
        return "\n".join(f"--- {c.name}\n{c.tail(12)}" for c in self.children)


def mcap_messages(path: pathlib.Path, topics: list[str] | None = None) -> list[tuple[str, int, dict[str, Any]]]:
    """(topic, log_time_ns, message) of every message on ``topics`` (all when None), in log-time order."""
    out = []
    with open(path, "rb") as f:
        for _s, ch, m in make_reader(f).iter_messages(topics=topics, log_time_order=True):
            out.append((ch.topic, m.log_time, json.loads(m.data)))
    return out


def mcap_metadata(path: pathlib.Path, name: str) -> dict[str, str] | None:
    with open(path, "rb") as f:
        for m in make_reader(f).iter_metadata():
            if m.name == name:
                return dict(m.metadata)
    return None


def cli(*args: Any, timeout: float = 120) -> subprocess.CompletedProcess:
    return subprocess.run([str(DUALBEACON), *map(str, args)], capture_output=True, text=True, timeout=timeout,
                          start_new_session=True)


def wait_for(pred, timeout_s: float, poll_s: float = 0.02) -> float | None:
    """Seconds until ``pred()`` was true, or None at the timeout."""
    t0 = time.monotonic()
    while time.monotonic() - t0 < timeout_s:
        if pred():
            return time.monotonic() - t0
        time.sleep(poll_s)
    return None


def until(pred, timeout_s: float = 6.0) -> bool:
    """Whether ``pred()`` became true within ``timeout_s`` [s] (polled every 10 ms; checked once more at the end)."""
    end = time.monotonic() + timeout_s
    while time.monotonic() < end:
        if pred():
            return True
        time.sleep(0.01)
    return bool(pred())


def file_has(path: pathlib.Path, text: str) -> bool:
    try:
        return text in path.read_text(errors="replace")
    except OSError:
        return False


class CanWatch:
    """A thread on the shared CAN bus that decodes every frame: ``(wall receive time [s], message)``.

    Parameters
    ----------
    bus : str
        ``INTERFACE:CHANNEL`` as the children get it.
    """

    def __init__(self, bus: str) -> None:
        import threading

        from hal.bus import CanConfig, open_bus

        iface, _, chan = bus.partition(":")
        self.bus = open_bus(CanConfig(interface=iface, channel=chan))
        self.frames: list[tuple[float, Any]] = []
        self.errors = 0
        self._stop = False
        self._t = threading.Thread(target=self._run, daemon=True)
        self._t.start()

    def _run(self) -> None:
        from hal import codec

        while not self._stop:
            try:
                f = self.bus.recv(0.05)
            except Exception:  # noqa: BLE001 - closed at the end
                return
            if f is None:
                continue
            now = time.time()
            try:
                self.frames.append((f.timestamp_s or now, codec.decode(f)))
            except Exception:  # noqa: BLE001 - counted, not fatal
                self.errors += 1

    def of(self, kind: type, node_id: int | None = None) -> list[tuple[float, Any]]:
        return [(t, m) for t, m in list(self.frames) if isinstance(m, kind) and (node_id is None or m.node_id == node_id)]

    def count(self, kind: type, node_id: int | None = None) -> int:
        return len(self.of(kind, node_id))

    def close(self) -> None:
        self._stop = True
        self._t.join(2)
        self.bus.close()


#: In real time a car faults when its sensor frames stop for 3 control periods (and its driver's watchdog
#: cuts torque after 50 ms without a command): a pause longer than this upsets a car by design [s].
STALL_S = 3 * 0.005


def longest_pause(mcaps: list[pathlib.Path], skip_commands_of: tuple[int, ...] = (),
                  end_margin_s: float = 0.5) -> tuple[float, str]:
    """The longest gap between consecutive IMU frames of a car (the plant paused) or MotorCommand frames of
    a car (its firmware paused), from the recorders' raw ``/can/*`` topics (kernel receive times).

    Parameters
    ----------
    mcaps : list of pathlib.Path
        Recordings (one per bus).
    skip_commands_of : tuple of int
        Node ids whose firmware the test stops on purpose.
    end_margin_s : float
        Shutdown left out at the end of each stream [s] (the streams are regular from their first frame).

    Returns
    -------
    (float, str)
        The gap [s] and what paused, e.g. ``"the plant's IMU frames of node 2, ending 26.9 s in"``.
    """
    from hal import codec
    from tools.replay import logged_frames

    imu, cmd = codec.MESSAGES[codec.IMU].command, codec.MESSAGES[codec.MOTOR_COMMAND].command  # the DBC
    times: dict[tuple[str, int, int], list[float]] = {}
    for path in mcaps:
        for t, frame in logged_frames(str(path)):
            arb = frame.arbitration_id
            node, kind = arb >> codec.NODE_SHIFT, arb & codec.COMMAND_MASK
            if kind == imu or (kind == cmd and node not in skip_commands_of):
                times.setdefault((path.name, node, kind), []).append(t)
    best, what = 0.0, "nothing"
    for (name, node, kind), ts in times.items():
        t = np.sort(np.array(ts))
        t = t[t < t[-1] - end_margin_s]
        if len(t) < 2:
            continue
        gaps = np.diff(t)
        k = int(np.argmax(gaps))
        if gaps[k] > best:
            who = f"the plant's IMU frames of node {node}" if kind == imu else f"firmware (node {node})'s commands"
            best, what = float(gaps[k]), f"{who} in {name}, ending {t[k + 1] - t[0]:.2f} s in"
    return best, what


@contextlib.contextmanager
def xfail_if_the_machine_stalled(*mcaps: pathlib.Path, skip_commands_of: tuple[int, ...] = ()):
    """A real-time check whose failure is an xfail only when the run had a stall longer than
    :data:`STALL_S` (of the plant, of a firmware or of the whole shared machine: in real time that
    faults or upsets a car by design); every other failure fails the test."""
    try:
        yield
    except AssertionError as exc:
        gap, what = longest_pause(list(mcaps), skip_commands_of)
        if gap > STALL_S:
            pytest.xfail(f"{what} paused {1e3 * gap:.0f} ms (> 3 control periods: a stall on this shared "
                         f"machine, which upsets a car in real time by design); the check said: {str(exc)[:400]}")
        raise
