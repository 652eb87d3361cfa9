"""The firmware shell: its pure helpers, the timer loop over a fake clock, scheduling and the launcher's options."""
from __future__ import annotations

import os
import pathlib
import time

import numpy as np
import pytest

from firmware_py import deadline as dl, loops, sensor_stream as ss
from firmware_py.inputs import predict_position
from hal import codec
from hal.car_io import CarIO, SensorSet
from hal.frames import EncoderSample, ImuSample
from tests.fake_clock import FakeClock as _FakeClockTime


def run_child(code: str) -> "subprocess.CompletedProcess[str]":
    """Run ``code`` in a fresh interpreter (scheduling is per thread and would stay with the test run)."""
    import subprocess
    import sys

    return subprocess.run([sys.executable, "-c", code], capture_output=True, text=True, timeout=60, check=True)


@pytest.mark.parametrize("x, v, age, want", [
    (1.0, 0.5, 0.0, 1.0),          # a fresh beacon is used as it is
    (1.0, 0.5, 0.02, 1.01),        # 20 ms old at 0.5 m/s: 1 cm further on
    (-2.0, -0.5, 0.01, -2.005),    # reversing
    (1.0, 0.5, -0.003, 1.0),       # a negative age (clock step) is not extrapolated backwards
    (1.0, 0.5, 5.0, 1.1),          # clipped at 0.2 s
])

def test_predict_position(x: float, v: float, age: float, want: float) -> None:
    assert predict_position(x, v, age) == pytest.approx(want, abs=1e-12)


def test_freeze_heap_makes_a_full_collection_cheap() -> None:
    """After ``freeze_heap`` the start-up objects are in the permanent generation: not walked."""
    import gc

    from base.realtime import freeze_heap

    before = gc.get_freeze_count()
    try:
        freeze_heap()
        assert gc.get_freeze_count() > before + 10_000  # numpy, numba, ... are imported here
    finally:
        gc.unfreeze()


class _StandInIO:
    """A stand-in for hal.car_io.CarIO (only ``read_sensors``): one set per step below ``n_sets``, then none."""

    def __init__(self, n_sets: int) -> None:
        self.n_sets, self.given_for, self.shell = n_sets, -1, None

    def read_sensors(self, timeout_s: float) -> SensorSet | None:
        k = self.shell.k
        if k < self.n_sets and self.given_for != k:
            self.given_for = k
            return SensorSet(ImuSample(1, 0.0, 0.0, 0.0, 9.81), EncoderSample(1, 0, 0), time.time())
        return None


class _StandInShell:
    """A stand-in for CarShell: counts cycles and what each one got."""

    dt = 0.001

    def __init__(self, io: _StandInIO) -> None:
        self.io, self.k, self.overruns = io, 0, 0
        io.shell = self
        self.loop_period_s = self.compute_s = 0.0
        self.got: list[bool] = []

    def step(self, sensors: object | None, sensor_age_s: float = 0.0) -> object:
        self.got.append(sensors is not None)
        self.k += 1
        return self.k

    def act(self, cmd: object) -> None:
        pass


def test_timer_loop_ends_when_the_plant_stops_after_the_duration() -> None:
    """Past ``end_step``, two periods without sensors end the loop before the core sees a timeout; before it,
    missing sensors go to the core (which faults on them)."""
    run_timer = loops.run_timer

    shell = _StandInShell(_StandInIO(n_sets=30))
    assert run_timer(shell, steps=200, speed=1.0, stop=[False], end_step=20, end_after_missing=2) is True
    assert shell.got[-1] is False and shell.got[:-1].count(False) == 0  # the core saw one missing period
    assert 30 <= shell.k < 200

    early = _StandInShell(_StandInIO(n_sets=5))  # sensors stop before end_step: the core gets every miss
    assert run_timer(early, steps=15, speed=1.0, stop=[False], end_step=20, end_after_missing=2) is False
    assert early.got.count(False) >= 3


def test_newest_of_two_reads_keeps_the_later_set_and_counts_both() -> None:
    newest_of = ss.newest_of

    def s(periods: int, t: float) -> SensorSet:
        return SensorSet(ImuSample(1, t, 0.0, 0.0, 9.81), EncoderSample(1, 0, 0), t, periods)

    assert newest_of(None, None) is None
    a, b = s(1, 1.0), s(2, 2.0)
    assert newest_of(a, None) is a and newest_of(None, b) is b
    got = newest_of(s(1, 1.0), s(2, 2.0))
    assert got.timestamp_s == 2.0 and got.periods == 3     # the early set's period is not lost to the lag count


@pytest.mark.parametrize("lag, cycles, periods, want", [
    (0, 1, 1, 0),       # this period's set, as due
    (0, 1, None, 1),    # none arrived: the set in use is now one period old
    (1, 1, 1, 1),       # the plant stays a period late: the newest set is still one old
    (1, 1, 2, 0),       # ... and catches up
    (0, 1, 2, -1),      # a cycle that started late read the next period's set
    (0, 2, 2, 0),       # an overrun skipped a cycle: the step after it reads the newest set
    (0, 3, 1, 2),       # a long stall without sensors
    (0, 1, 12, -2),     # clipped
    (17, 5, None, 20),  # clipped
])
def test_sensor_lag(lag: int, cycles: int, periods: int | None, want: int) -> None:
    sensor_lag = ss.sensor_lag

    s = None if periods is None else SensorSet(ImuSample(1, 0.0, 0.0, 0.0, 9.81), EncoderSample(1, 0, 0), 0.0, periods)
    assert sensor_lag(lag, cycles, s) == want


def test_a_cycle_after_skipped_ones_steps_their_time_and_keeps_the_heartbeat(tmp_path, monkeypatch) -> None:
    """A real CarShell on a virtual bus: after an overrun skipped cycles (``run_timer`` adds them to ``k``),
    the next cycle steps the core over all of them (dt and the CSI's configuration for it), and the
    10 Hz heartbeat due in the skipped cycles still goes out."""
    from firmware_py import core
    from firmware_py.sensor_stream import MAX_STEP_PERIODS
    from firmware_py.shell import CarShell
    from hal.bus import CanConfig, open_bus
    from hal.frames import Heartbeat
    from tests.sitl_helpers import one_car
    from base.config import load_scenario

    sc = load_scenario(one_car(tmp_path, "skips"))
    cfg = CanConfig("virtual", f"skips-{id(tmp_path)}")
    car_bus, tap = open_bus(cfg), open_bus(cfg)
    steps: list[tuple[float, float]] = []
    real = core.step_packed

    def spy(cfg_, s, inp, enc, nb_x, nb_v, nb_off, nb_w, dt):  # records, then runs the real core
        steps.append((dt, cfg_.dt_s))
        return real(cfg_, s, inp, enc, nb_x, nb_v, nb_off, nb_w, dt)

    try:
        shell = CarShell(sc, "A", CarIO(car_bus, 1), None, lockstep=False)
        monkeypatch.setattr(core, "step_packed", spy)
        s = SensorSet(ImuSample(1, 0.0, 0.0, 0.0, 9.81), EncoderSample(1, 0, 0), 0.0)
        for _ in range(18):
            shell.cycle(s)
        shell.k += 4                                   # an overrun skipped the cycles k = 18..21
        shell.cycle(s)
        shell.k += 200                                 # a stall: integrated as MAX_STEP_PERIODS at most
        shell.cycle(s)
        dt = shell.dt
        assert steps[:18] == [(dt, dt)] * 18
        assert steps[18] == (5 * dt, 5 * dt)
        assert steps[19] == (MAX_STEP_PERIODS * dt, MAX_STEP_PERIODS * dt)
        beats = []
        while (f := tap.recv(0.2)) is not None:
            m = codec.decode(f)
            if isinstance(m, Heartbeat):
                beats.append(m)
        # due at k = 0, 20 (skipped: sent by the cycle after) and 40..220 (one for the stall's cycle)
        assert len(beats) == 3, beats
    finally:
        car_bus.close()
        tap.close()


@pytest.mark.parametrize("n, want", [
    (1, [1.0]),
    (3, [1.0, 2.2, 3.4]),                 # the 3-car SITL: 1.2 ms apart
    (6, [1.0, 1.5, 2.0, 2.5, 3.0, 3.5]),  # squeezed to end by 70 % of the 5 ms period
])
def test_the_launcher_staggers_the_cars_sensor_phases(n: int, want: list[float]) -> None:
    from tools.cmd_sitl import staggered_phases_ms

    assert staggered_phases_ms(n, 5.0) == pytest.approx(want)


@pytest.mark.parametrize("option, value, want", [("--sensor-phase-ms", "4.5", "0 to 4 ms"),
                                                  ("--spin-us", "1500", "0 to 1000 us"),
                                                  ("--spin-us", "-1", "0 to 1000 us")])
def test_firmware_rejects_a_sensor_phase_or_spin_out_of_range(tmp_path, option: str, value: str, want: str) -> None:
    from tests.sitl_helpers import cli, one_car

    r = cli("firmware", "--scenario", one_car(tmp_path, "phase"), "--robot", "A", "--no-zenoh", "--bus", "virtual:x",
            option, value, timeout=60)
    assert r.returncode == 2, (r.returncode, r.stderr[-500:])
    assert option in r.stderr and want in r.stderr, r.stderr[-500:]


class _DriftingSensorIO:
    """Sensor sets arriving every ``period * (1 + drift)`` of the fake clock (a sensor clock off by ``drift``)."""

    def __init__(self, clock: _FakeClockTime, period: float, drift: float, t0: float) -> None:
        self.clock, self.step, self.t0, self.n = clock, period * (1.0 + drift), t0, 0
        self.reads: list[float] = []   # the fake clock when each set was taken

    def arrival(self, n: int) -> float:
        return self.t0 + n * self.step

    def read_sensors(self, timeout_s: float) -> SensorSet | None:
        """As ``CarIO.read_sensors``: the next set once it has arrived, waiting up to ``timeout_s``."""
        if self.arrival(self.n) > self.clock.now + timeout_s:
            self.clock.now += timeout_s
            return None
        self.clock.now = max(self.clock.now, self.arrival(self.n))
        self.reads.append(self.clock.now)
        s = SensorSet(ImuSample(1, 0.0, 0.0, 0.0, 9.81), EncoderSample(1, 0, 0),
                      self.arrival(self.n) + _FakeClockTime.EPOCH)
        self.n += 1
        return s


class _RecordingShell(_StandInShell):
    """The stand-in shell, recording each cycle's start, the newest set's arrival and the sensor age."""

    dt = 0.005
    step_time_s = 0.0004

    def __init__(self, io, clock) -> None:
        super().__init__(io)
        self.clock, self.rows, self.sent = clock, [], []

    def step(self, sensors, sensor_age_s: float = 0.0) -> int:
        self.rows.append((self.clock.now, self.io.arrival(self.io.n - 1), sensors is not None, sensor_age_s))
        self.clock.now += self.step_time_s            # compute
        self.k += 1
        return self.k

    def act(self, cmd: int) -> None:
        self.sent.append((cmd, self.clock.now))


@pytest.mark.parametrize("drift", [+8e-4, -8e-4])
def test_timer_deadlines_follow_a_drifting_sensor_clock(monkeypatch, drift: float) -> None:
    """A sensor clock 800 ppm off (16 ms over 20 s: three periods): the deadlines follow the stream, so
    every cycle steps on its own set, fresh (age 0), as it arrives, and sends within 0.5 ms of the phase
    after it. The negative control (no phase correction) slips: cycles without a set, and sets read as a
    period old or new."""
    shell_io: list = []

    def run(gain: float):
        clock = _FakeClockTime()
        monkeypatch.setattr(dl, "PHASE_GAIN", gain)
        io = _DriftingSensorIO(clock, 0.005, drift, t0=clock.now)
        shell_io.append(io)
        shell = _RecordingShell(io, clock)
        first = io.read_sensors(0.0)
        loops.run_timer(shell, steps=4000, speed=1.0, stop=[False], first=first, first_rx_s=clock.now, clock=clock)
        return shell.rows[200:], shell.sent[200:]

    rows, sent = run(dl.PHASE_GAIN)
    assert all(got for _, _, got, _ in rows)
    assert all(age == 0.0 for *_, age in rows)
    # the command of each step is sent at its deadline, the phase after the set
    assert [k for k, _ in sent] == list(range(201, 4001))
    phase = np.array([t - rx for (_, rx, _, _), (_, t) in zip(rows, sent)])
    # (a proportional loop lags a drift: 1 ms + drift * period / PHASE_GAIN = 1 +- 0.4 ms here)
    assert phase.min() > 0.00055 and phase.max() < 0.00145, (phase.min(), phase.max())
    # the core steps COMPUTE_LEAD_S before that deadline, on a set that arrived by then (or as it arrives)
    ahead = np.array([t - t_step for (t_step, _, _, _), (_, t) in zip(rows, sent)])
    assert np.all(np.abs(ahead - np.minimum(dl.COMPUTE_LEAD_S, phase)) < 2e-5), ahead
    slipped, _ = run(0.0)
    assert any(not got for _, _, got, _ in slipped) or any(age != 0.0 for *_, age in slipped)


@pytest.mark.parametrize("oversleep_ms", [0.0, 0.2])
def test_the_core_steps_ahead_and_the_command_leaves_at_the_deadline(oversleep_ms: float) -> None:
    """Sets arrive 1 ms before their deadline. The loop sleeps to COMPUTE_LEAD_S before it, steps, then
    sleeps to ``spin_s`` before it and spins the rest: each command leaves at its deadline, also when every
    sleep wakes 0.2 ms late (a VM's timer). The negative control (no spin) sends 0.2 ms late."""
    def run(spin_s: float) -> tuple[np.ndarray, np.ndarray]:
        clock = _FakeClockTime(oversleep_s=1e-3 * oversleep_ms)
        io = _DriftingSensorIO(clock, 0.005, 0.0, t0=clock.now)
        shell = _RecordingShell(io, clock)
        first = io.read_sensors(0.0)
        loops.run_timer(shell, steps=400, speed=1.0, stop=[False], first=first, first_rx_s=clock.now, spin_s=spin_s, clock=clock)
        deadlines = np.array([rx for _, rx, _, _ in shell.rows[100:]]) + loops.SENSOR_PHASE_S
        steps = np.array([t for t, *_ in shell.rows[100:]]) - deadlines
        sends = np.array([t for _, t in shell.sent[100:]]) - deadlines
        return steps, sends

    steps, sends = run(3e-4)
    assert np.all(np.abs(steps + dl.COMPUTE_LEAD_S - 1e-3 * oversleep_ms) < 1e-5), steps[:5]
    assert np.all((sends >= 0.0) & (sends < 1e-5)), sends[:5]   # spun to the deadline (a few clock ticks)
    if oversleep_ms:
        _, slept = run(0.0)
        assert np.all(np.abs(slept - 1e-3 * oversleep_ms) < 1e-5), slept[:5]


@pytest.mark.parametrize("speed, spun_s", [(1.0, 3e-4), (10.0, 5e-5)])
def test_the_spin_is_at_most_a_tenth_of_the_period(speed: float, spun_s: float) -> None:
    """A 0.3 ms spin before each deadline; at --speed 10 (a 0.5 ms period) it is cut to a tenth of the
    period, 0.05 ms, rather than spinning through most of it."""
    clock = _FakeClockTime()
    io = _DriftingSensorIO(clock, 0.005 / speed, 0.0, t0=clock.now)
    shell = _RecordingShell(io, clock)
    shell.step_time_s = 1e-5
    first = io.read_sensors(0.0)
    loops.run_timer(shell, steps=300, speed=speed, stop=[False], first=first, first_rx_s=clock.now, spin_s=3e-4, clock=clock)
    woke = np.array(clock.woke)
    spins = [t - woke[woke < t][-1] for _, t in shell.sent[100:]]   # from the last wake-up to the send
    assert len(spins) == 200 and np.allclose(spins, spun_s, atol=2e-6), (min(spins), max(spins))
    assert shell.overruns == 0


def test_set_realtime_priority_sets_the_nice_value_and_says_so() -> None:
    """In a child process (nice is per thread on Linux and would stay with the test run): a nice value
    is applied and reported; one the process may not take is refused, said, and it runs on."""
    code = ("import os; from base.realtime import set_realtime_priority as s; "
            "print(s(0, 7)); print(os.getpriority(os.PRIO_PROCESS, 0)); print(s(0, 0))")
    out = run_child(code)
    assert out.stdout.split("\n")[:3] == ["normal scheduling, nice 7", "7", "normal scheduling"], out.stdout
    lower = ("import os; os.setpriority(os.PRIO_PROCESS, 0, 5); from base.realtime import "
             "set_realtime_priority as s; os.setuid(65534) if os.geteuid() == 0 else None; print(s(0, -5))")
    out = run_child(lower)
    assert out.stdout.startswith("normal scheduling (nice -5 refused"), out.stdout
    # SCHED_FIFO refused: the process falls back to the nice value and the slice, and says so
    fifo = ("import os; from base.realtime import set_realtime_priority as s; "
            "os.setuid(65534) if os.geteuid() == 0 else None; print(s(20, 0, 100e-6)); "
            "print(os.sched_getscheduler(0) == os.SCHED_OTHER)")
    out = run_child(fifo)
    said, other = out.stdout.split("\n")[:2]
    assert said.startswith("normal scheduling (SCHED_FIFO 20 refused: "), said
    assert said.endswith(", slice 0.1 ms)") or "slice ignored" in said, said
    assert other == "True"
    if os.geteuid() == 0:   # and granted where it may: SCHED_FIFO, every later thread too
        code = ("import os, threading; from base.realtime import set_realtime_priority as s; "
                "print(s(20, -5, 100e-6)); t = threading.Thread(target=lambda: print(os.sched_getscheduler(0) "
                "== os.SCHED_FIFO, os.sched_getparam(0).sched_priority)); t.start(); t.join()")
        out = run_child(code)
        assert out.stdout.split("\n")[:2] == ["SCHED_FIFO priority 20 (I/O threads 19)", "True 20"], out.stdout


def _launcher_option(tmp_path, option: str):
    """A function of launcher arguments giving ``option``'s value in the plant's, firmware A's and the
    recorder's command lines as ``dualbeacon sitl`` builds them (None where it is not passed)."""
    from tests.sitl_helpers import one_car, sitl_args
    from tools.cmd_sitl import build_children
    from base.config import load_scenario

    scen = one_car(tmp_path, option.strip("-"))
    sc = load_scenario(scen)

    def value(*extra: str) -> dict[str, str | None]:
        kids = build_children(sc, str(scen), tmp_path / "out", sitl_args(scen, tmp_path / "out", *extra),
                              "virtual", "x")
        return {k.name: (k.argv[k.argv.index(option) + 1] if option in k.argv else None) for k in kids
                if k.name in ("plant", "firmware-A", "recorder")}

    return value


def test_the_launcher_runs_the_plant_and_firmwares_at_higher_priority_in_real_time(tmp_path) -> None:
    from tools.cmd_sitl import CONTROL_NICE

    nices = _launcher_option(tmp_path, "--nice")
    assert nices() == {"plant": str(2 * CONTROL_NICE), "firmware-A": str(CONTROL_NICE), "recorder": "10"}
    assert nices("--control-nice", "0") == {"plant": "0", "firmware-A": "0", "recorder": "10"}
    assert nices("--lockstep") == {"plant": None, "firmware-A": None, "recorder": "0"}
    assert nices("--control-slice-us", "0") == nices()
    assert nices("--control-slice-us", "0", "--lockstep") == nices("--lockstep")


def test_the_launcher_runs_the_control_processes_under_sched_fifo_in_real_time(tmp_path) -> None:
    from tools.cmd_sitl import CONTROL_RT_PRIORITY

    prios = _launcher_option(tmp_path, "--rt-priority")
    rt = CONTROL_RT_PRIORITY
    assert prios() == {"plant": str(rt + 10), "firmware-A": str(rt), "recorder": "0"}
    assert prios("--rt-priority", "40") == {"plant": "50", "firmware-A": "40", "recorder": "0"}
    assert prios("--rt-priority", "0") == {"plant": "0", "firmware-A": "0", "recorder": "0"}
    assert prios("--lockstep") == {"plant": None, "firmware-A": None, "recorder": "0"}


def test_the_launcher_gives_the_control_processes_a_short_slice_in_real_time(tmp_path) -> None:
    from tests.sitl_helpers import sitl_args
    from tools.cmd_sitl import CONTROL_SLICE_US

    slices = _launcher_option(tmp_path, "--slice-us")
    assert slices() == {"plant": repr(CONTROL_SLICE_US), "firmware-A": repr(CONTROL_SLICE_US), "recorder": None}
    assert slices("--control-slice-us", "250") == {"plant": "250.0", "firmware-A": "250.0", "recorder": None}
    # lockstep has no deadlines (measured: no gain); under SCHED_FIFO the slice is the fallback
    assert set(slices("--lockstep").values()) == {None}
    assert slices("--rt-priority", "0") == slices()
    with pytest.raises(SystemExit):
        sitl_args(tmp_path / "x.yaml", tmp_path / "out", "--control-slice-us", "50")   # the kernel's minimum: 100 us


def test_the_launcher_runs_every_lockstep_process_as_sched_batch(tmp_path) -> None:
    from tests.sitl_helpers import one_car, sitl_args
    from tools.cmd_sitl import build_children
    from base.config import load_scenario

    scen = one_car(tmp_path, "batch")
    sc = load_scenario(scen)

    def batched(*extra: str) -> dict[str, bool]:
        kids = build_children(sc, str(scen), tmp_path / "out", sitl_args(scen, tmp_path / "out", *extra),
                              "virtual", "x")
        return {k.name: "--batch" in k.argv for k in kids}

    assert batched("--lockstep") == {"recorder": True, "firmware-A": True, "remote": False, "plant": True}
    assert set(batched().values()) == {False}   # real time keeps wake-up preemption: deadlines count


def test_batch_scheduling_reaches_every_thread_and_keeps_the_nice_value() -> None:
    """In a child process: a thread started before the call and one started after both run under
    SCHED_BATCH, at the nice value asked for; no privilege is needed."""
    code = ("import os, threading; from base.realtime import set_realtime_priority as s; "
            "e = threading.Event(); t = threading.Thread(target=e.wait); t.start(); print(s(0, 4, batch=True)); "
            "u = threading.Thread(target=lambda: print(os.sched_getscheduler(0) == os.SCHED_BATCH)); u.start(); "
            "u.join(); print(os.sched_getscheduler(0) == os.SCHED_BATCH, "
            "os.sched_getscheduler(t.native_id) == os.SCHED_BATCH, os.getpriority(os.PRIO_PROCESS, t.native_id)); "
            "e.set(); t.join()")
    out = run_child(code)
    assert out.stdout.split("\n")[:3] == ["normal scheduling, nice 4, SCHED_BATCH", "True", "True True 4"], out.stdout


def test_a_refused_sched_batch_is_said_and_the_process_runs_on() -> None:
    """A sandbox (seccomp) may refuse sched_setscheduler. MOCK: the refusal is a stand-in raising EPERM,
    as no refusing sandbox is at hand; the nice value still applies, and the line says what happened."""
    code = ("import os, errno; from base.realtime import set_realtime_priority as s\n"
            "def refuse(*a): raise PermissionError(errno.EPERM, 'Operation not permitted')\n"
            "os.sched_setscheduler = refuse\n"
            "print(s(0, 2, batch=True)); print(os.sched_getscheduler(0) == os.SCHED_OTHER, os.getpriority(os.PRIO_PROCESS, 0))")
    out = run_child(code)
    assert out.stdout.split("\n")[:2] == ["normal scheduling (nice 2, SCHED_BATCH refused: Operation not permitted)",
                                          "True 2"], (out.stdout, out.stderr)


def test_set_realtime_priority_sets_the_slice_and_threads_inherit_it() -> None:
    """In a child process: the slice is set through sched_setattr, read back, and inherited by a thread
    started afterwards (the Zenoh and publisher threads start after it); a slice out of range is refused,
    said, and the process runs on."""
    code = ("import os, threading, time; from base.realtime import set_realtime_priority as s; "
            "print(s(0, 0, 250e-6)); t = threading.Thread(target=time.sleep, args=(0.5,)); t.start(); "
            "print(sorted({l.split()[-1] for tid in os.listdir('/proc/self/task') "
            "for l in open(f'/proc/self/task/{tid}/sched') if l.startswith('se.slice')})); "
            "print(len(os.listdir('/proc/self/task'))); print(s(0, 0, 20e-6))")
    out = run_child(code)
    said, slices, threads, refused = out.stdout.split("\n")[:4]
    if "ignored by this kernel" in said:
        pytest.skip(f"this kernel ({os.uname().release}) has no custom EEVDF slices (6.12+): {said}")
    assert said == "normal scheduling, slice 0.25 ms", out.stdout
    assert int(threads) >= 2 and slices == "['250000']", out.stdout   # every thread, the new one too
    assert refused.startswith("normal scheduling (slice 0.02 ms refused: slice must be 100 us"), out.stdout


def test_scheduling_reaches_the_threads_started_before_it() -> None:
    """The firmware and the plant set their scheduling after their start-up, when the Zenoh session's and
    the publisher threads already run: every thread gets it (nice, slice, the CPU affinity, and as root
    SCHED_FIFO, one priority below the calling thread's: I/O must not delay the control loop; the tests
    above show that threads started later inherit it). In a child process."""
    code = ("import os, threading; from base.realtime import set_realtime_priority as s, pin_cpus as p; "
            "e = threading.Event(); t = threading.Thread(target=e.wait); t.start(); "
            "print(s(0, 3, 250e-6)); print(os.getpriority(os.PRIO_PROCESS, t.native_id)); "
            "print([l.split()[-1] for l in open(f'/proc/self/task/{t.native_id}/sched') if l.startswith('se.slice')]); "
            "cpu = min(os.sched_getaffinity(0)); p(frozenset({cpu})); "
            "print(os.sched_getaffinity(t.native_id) == {cpu}); e.set(); t.join()")
    said, nice, slices, pinned = run_child(code).stdout.split("\n")[:4]
    assert nice == "3" and pinned == "True", (said, nice, pinned)
    if "ignored by this kernel" not in said:
        assert said == "normal scheduling, nice 3, slice 0.25 ms" and slices == "['250000']", (said, slices)
    if os.geteuid() == 0:
        code = ("import os, threading; from base.realtime import set_realtime_priority as s; "
                "e = threading.Event(); t = threading.Thread(target=e.wait); t.start(); print(s(20)); "
                "print(os.sched_getscheduler(t.native_id) == os.SCHED_FIFO, "
                "os.sched_getparam(t.native_id).sched_priority); e.set(); t.join()")
        out = run_child(code)
        assert out.stdout.split("\n")[:2] == ["SCHED_FIFO priority 20 (I/O threads 19)", "True 19"], out.stdout


ROOT = pathlib.Path(__file__).resolve().parent.parent
VICTIM = """
import os, sys, time
os.sched_setaffinity(0, {0}); os.sched_setscheduler(0, os.SCHED_FIFO, os.sched_param(20))
print("ready", flush=True)
t = time.monotonic(); end = t + float(sys.argv[1]); worst = 0.0
while t < end:
    time.sleep(0.001); n = time.monotonic(); worst = max(worst, n - t); t = n
print(worst)
"""


@pytest.mark.skipif(os.geteuid() != 0, reason="SCHED_FIFO needs root")
def test_a_firmware_starting_and_ending_does_not_stall_a_running_real_time_loop() -> None:
    """A real-time loop (SCHED_FIFO 20, CPU 0, waking every 1 ms) runs while a firmware with the same
    priority and CPU starts, waits for a plant that never comes, and exits. Its start-up (imports,
    CarShell's warm-up: ~0.3 s of CPU) and its teardown run under normal scheduling, so the loop never
    waits for them. With SCHED_FIFO set first (before 8th session) the loop stalled 64-179 ms here; its
    own worst wake-up alone is ~6 ms. A stall of this VM can also reach tens of ms, hence two tries."""
    import subprocess
    import sys

    worst = []
    for _ in range(2):
        victim = subprocess.Popen([sys.executable, "-c", VICTIM, "4.5"], stdout=subprocess.PIPE, text=True)
        assert victim.stdout.readline().strip() == "ready"
        fw = subprocess.run([sys.executable, "-m", "tools.cli", "firmware", "--scenario",
                             str(ROOT / "scenarios" / "paper" / "first_order_undirected.yaml"), "--robot", "A",
                             "--bus", f"virtual:victim-{os.getpid()}", "--no-zenoh", "--rt-priority", "20",
                             "--cpus", "0", "--ready-timeout", "1"], cwd=ROOT, capture_output=True, text=True,
                            timeout=60)
        assert "SCHED_FIFO priority 20 (I/O threads 19), CPU 0" in fw.stderr and "no sensor frames" in fw.stderr, fw.stderr[-500:]
        worst.append(float(victim.communicate(timeout=30)[0]) * 1e3)
        if worst[-1] < 40.0:
            break
    print(f"the real-time loop's worst wake-up while the firmware started and ended: {worst} ms")
    assert min(worst) < 40.0, worst


class _AliasingSensorIO(_DriftingSensorIO):
    """Sets every period, but 16 in a row are lost at ``lose_from`` and the next says ``periods == 1``:
    what a 4-bit rolling counter reports after 16 lost frames."""

    def __init__(self, clock: _FakeClockTime, period: float, t0: float, lose_from: int) -> None:
        super().__init__(clock, period, 0.0, t0)
        self.lose_from = lose_from

    def read_sensors(self, timeout_s: float) -> SensorSet | None:
        while self.lose_from <= self.n < self.lose_from + 16 and self.arrival(self.n) <= self.clock.now + timeout_s:
            self.n += 1                                   # lost on the bus: never arrives
        return super().read_sensors(timeout_s)


def test_a_lag_count_gone_wrong_is_resynchronised(monkeypatch) -> None:
    """16 frames lost in a row look like none to the counter, so the count says the newest set is 16
    periods old for ever. The timer takes the stream as it is after LAG_RESYNC_CYCLES cycles; the
    negative control (no resync) keeps the wrong age to the end."""
    def ages(resync: int) -> list[float]:
        clock = _FakeClockTime()
        monkeypatch.setattr(ss, "LAG_RESYNC_CYCLES", resync)
        io = _AliasingSensorIO(clock, 0.005, clock.now, lose_from=100)
        shell = _RecordingShell(io, clock)
        first = io.read_sensors(0.0)
        loops.run_timer(shell, steps=300, speed=1.0, stop=[False], first=first, first_rx_s=clock.now, clock=clock)
        return [age for *_, age in shell.rows]

    back = 116 + ss.LAG_RESYNC_CYCLES                  # sets again from cycle 116 on
    a = ages(ss.LAG_RESYNC_CYCLES)
    assert all(age == 0.0 for age in a[back:]), [(i, age) for i, age in enumerate(a) if age and i >= back][:5]
    b = ages(10 ** 6)
    assert all(age == 16 * 0.005 for age in b[back:]), b[back:back + 5]   # 16 periods "old" to the end


class _LateSetIO(_DriftingSensorIO):
    """Sets every period, set n arriving ``late_s[n]`` after its time."""

    def __init__(self, clock: _FakeClockTime, period: float, t0: float, late_s: dict[int, float]) -> None:
        super().__init__(clock, period, 0.0, t0)
        self.late_s = late_s

    def arrival(self, n: int) -> float:
        return super().arrival(n) + self.late_s.get(n, 0.0)


def _first_set_ends_the_wait(self: ss.SensorStream, deadline_s: float) -> SensorSet | None:
    """NEGATIVE CONTROL for ``SensorStream.wait_for_due``: returns on the first set to arrive, due or not."""
    s = ss.latest_sensors(self.io)
    wait = deadline_s - self.clock.monotonic()
    if s is None and wait > 0:
        got = self.io.read_sensors(wait)
        s = ss.newest_of(got, ss.latest_sensors(self.io)) if got is not None else None
    return s


def test_a_late_set_is_sent_on_at_once_and_the_next_cycle_waits_for_its_own(monkeypatch) -> None:
    """Set 50 arrives 1.5 ms late, past its cycle's 1 ms deadline. That cycle steps without it at the
    deadline and sends at once. The next finds set 50 queued at its step time, but it is a period old: it
    waits on for its own set (51, 0.3 ms late: after that step time, before the deadline) and steps on
    it fresh; so does every cycle after. The negative control returns on the queued set: that cycle
    steps on a set a period old."""
    def run() -> _RecordingShell:
        clock = _FakeClockTime()
        io = _LateSetIO(clock, 0.005, clock.now, {50: 0.0015, 51: 0.0003})
        shell = _RecordingShell(io, clock)
        first = io.read_sensors(0.0)
        loops.run_timer(shell, steps=120, speed=1.0, stop=[False], first=first, first_rx_s=clock.now, clock=clock)
        return shell

    shell = run()
    rows, t0 = shell.rows, shell.io.t0
    assert rows[50][2] is False and rows[50][0] == pytest.approx(t0 + 50 * 0.005 + 0.001, abs=1e-5)  # deadline
    assert shell.sent[50][1] == pytest.approx(rows[50][0] + 0.0004, abs=1e-5)                 # sent on at once
    assert all(got and age == 0.0 for _, _, got, age in rows[51:]), rows[51:55]
    assert rows[51][:2] == (pytest.approx(t0 + 51 * 0.005 + 0.0003, abs=1e-5), t0 + 51 * 0.005 + 0.0003)
    assert rows[52][0] == pytest.approx(t0 + 52 * 0.005 + 0.001 - dl.COMPUTE_LEAD_S, abs=1e-5)   # lead ahead
    assert all(t == pytest.approx(t0 + (k - 1) * 0.005 + 0.001, abs=1e-5) for k, t in shell.sent[51:])
    monkeypatch.setattr(ss.SensorStream, "wait_for_due", _first_set_ends_the_wait)
    behind = run().rows[51]
    assert behind[1] == t0 + 50 * 0.005 + 0.0015 and behind[3] == 0.005, behind   # set 50, a period old


@pytest.mark.parametrize("argv", [["firmware", "--robot", "A", "--nice", "25"],
                                  ["plant", "--nice", "-21"],
                                  ["plant", "--nice", "low"],
                                  ["sitl", "--out", "x", "--control-nice", "20"]])
def test_a_nice_value_outside_minus_20_to_19_is_a_usage_error(tmp_path, argv: list[str]) -> None:
    from tests.sitl_helpers import cli, one_car

    scen = str(one_car(tmp_path, "nice"))
    args = [*argv[:1], scen, *argv[1:]] if argv[0] == "sitl" else [*argv, "--scenario", scen]
    r = cli(*args, timeout=60)
    assert r.returncode == 2, (r.returncode, r.stderr[-500:])
    assert "nice value in -20..19" in r.stderr, r.stderr[-500:]


def test_the_launcher_pins_firmwares_and_plant_only_when_asked(tmp_path) -> None:
    cpus = _launcher_option(tmp_path, "--cpus")
    assert cpus() == {"plant": None, "firmware-A": None, "recorder": None}       # unpinned by default
    one = sorted(os.sched_getaffinity(0))[0]
    assert cpus("--firmware-cpus", str(one)) == {"plant": None, "firmware-A": str(one), "recorder": None}
    assert cpus("--firmware-cpus", str(one), "--plant-cpus", str(one)) == \
        {"plant": str(one), "firmware-A": str(one), "recorder": None}
    assert set(cpus("--firmware-cpus", str(one), "--lockstep").values()) == {None}


def test_cpu_lists_are_checked_and_pinning_is_inherited_by_later_threads() -> None:
    from base.realtime import parse_cpus

    allowed = sorted(os.sched_getaffinity(0))
    assert parse_cpus(",".join(map(str, allowed))) == frozenset(allowed)
    assert parse_cpus(f"{allowed[0]}-{allowed[0]}") == frozenset(allowed[:1])
    for bad, why in (("x", "expected a CPU list"), ("3-1", "expected a CPU list"), ("-1", "expected a CPU list"),
                     (str(max(allowed) + 64), "not available")):
        with pytest.raises(ValueError, match=why):
            parse_cpus(bad)
    cpu = allowed[-1]
    code = ("import os, threading; from base.realtime import pin_cpus; "
            f"print(pin_cpus(frozenset({{{cpu}}}))); t = threading.Thread(target=lambda: "
            "print(sorted(os.sched_getaffinity(0)))); t.start(); t.join()")
    out = run_child(code)
    assert out.stdout.split("\n")[:2] == [f", CPU {cpu}", f"[{cpu}]"], out.stdout
