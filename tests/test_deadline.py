"""The timer loop's pieces on a fake clock: the Deadline's phase lock, spin and overruns; the
SensorStream's lag and resync."""
from __future__ import annotations

import pytest

from firmware_py import deadline as dl, sensor_stream as ss
from firmware_py.deadline import Deadline
from firmware_py.sensor_stream import SensorStream
from hal.car_io import SensorSet
from hal.frames import EncoderSample, ImuSample
from tests.fake_clock import FakeClock

PERIOD, PHASE = 0.005, 0.001


def phase_errors(clock: FakeClock, offset_s: float, cycles: int) -> list[float]:
    """Deadlines started ``offset_s`` late against a sensor stream on the period grid: each cycle
    locks on its set's arrival; returns each deadline's error against arrival + PHASE, s."""
    t0 = clock.now
    d = Deadline(PERIOD, PHASE, 0.0, start_s=t0 + offset_s, clock=clock)
    errs = []
    for n in range(cycles):
        arrival = t0 + n * PERIOD
        clock.now = max(clock.now, arrival)
        d.ready()
        d.lock(arrival + clock.EPOCH)
        errs.append(d.next_s - (arrival + PHASE))
        clock.now = d.next_s
        assert d.advance() == 0
    return errs


def test_the_phase_lock_converges_on_the_sensor_phase() -> None:
    """0.4 ms off: each set pulls the deadline by PHASE_GAIN of the error, so the error shrinks by
    (1 - PHASE_GAIN) a cycle, to nothing."""
    errs = phase_errors(FakeClock(tick_s=0.0), 0.0004, 2000)
    assert errs[0] == pytest.approx(0.0004 * (1 - dl.PHASE_GAIN), abs=1e-12)
    assert all(0.0 < b < a for a, b in zip(errs, errs[1:500]))
    # to within the epoch receive stamp's resolution (2.4e-7 s at 1.8e9 s) times the gain
    assert abs(errs[-1]) < 1e-8


def test_a_phase_error_beyond_the_clip_moves_the_deadline_by_the_clipped_share() -> None:
    """2 ms off (a clock step, not a drift): the correction is PHASE_GAIN * PHASE_CLIP_S a cycle."""
    errs = phase_errors(FakeClock(), 0.002, 3)
    step = dl.PHASE_GAIN * dl.PHASE_CLIP_S
    assert [round(e, 12) for e in errs] == [round(0.002 - (n + 1) * step, 12) for n in range(3)]


def test_without_the_phase_gain_the_deadlines_keep_their_offset(monkeypatch) -> None:
    """NEGATIVE CONTROL: PHASE_GAIN 0 leaves the 0.4 ms offset as it is."""
    monkeypatch.setattr(dl, "PHASE_GAIN", 0.0)
    errs = phase_errors(FakeClock(), 0.0004, 100)
    assert errs[-1] == pytest.approx(0.0004, abs=1e-12)


def test_an_overrun_is_counted_and_its_missed_periods_skipped() -> None:
    """A cycle that ends 2.3 periods past its deadline: the next deadline is the first one still ahead,
    on the same phase (no burst of late cycles), and the two missed ones are counted."""
    clock = FakeClock()
    d = Deadline(PERIOD, PHASE, 0.0, clock=clock)
    first = d.next_s
    d.sleep_to_send()
    assert d.advance() == 0 and d.next_s == pytest.approx(first + PERIOD)
    clock.now = d.next_s + 0.3 * PERIOD          # a late cycle, done before the next deadline: no skip
    assert d.advance() == 0
    d.sleep_to_send()
    clock.now = d.next_s + 2.3 * PERIOD          # a stall: the deadlines 1 and 2 periods on are missed
    assert d.advance() == 2
    assert d.overruns == 2
    assert d.next_s > clock.now and (d.next_s - first) / PERIOD == pytest.approx(5.0)


def test_the_send_is_spun_to_the_deadline_when_the_timer_wakes_late() -> None:
    """Every sleep wakes 0.2 ms late: the last 0.3 ms are spun, so the send leaves at the deadline;
    the spin is cut to a tenth of a short period."""
    clock = FakeClock(oversleep_s=0.0002)
    d = Deadline(PERIOD, PHASE, 0.0003, clock=clock)
    for _ in range(10):
        d.sleep_to_send()
        assert 0.0 <= clock.now - d.next_s < 1e-6
        d.advance()
    assert Deadline(0.0005, 0.0001, 0.0003, clock=clock).spin_s == pytest.approx(0.00005)
    late = FakeClock(oversleep_s=0.0002)
    d = Deadline(PERIOD, PHASE, 0.0, clock=late)
    d.sleep_to_send()
    assert late.now - d.next_s == pytest.approx(0.0002, abs=1e-6)   # NEGATIVE CONTROL: no spin, late


class ScriptedSensors:
    """A SensorSource whose queue holds, for cycle ``n``, the sets ``script[n]`` (their ``periods``)."""

    def __init__(self, script: list[list[int]]) -> None:
        self.script, self.cycle = script, 0
        self.queue: list[int] = []

    def next_cycle(self) -> None:
        self.queue = list(self.script[self.cycle]) if self.cycle < len(self.script) else []
        self.cycle += 1

    def read_sensors(self, timeout_s: float | None) -> SensorSet | None:
        if not self.queue:
            return None
        return SensorSet(ImuSample(1, 0.0, 0.0, 0.0, 9.81), EncoderSample(1, 0, 0), 0.0, self.queue.pop(0))


def lags(script: list[list[int]], skipped: dict[int, int] | None = None) -> list[tuple[int, bool, int]]:
    """(lag, got a set, missing) per cycle of a stream on ``script`` (cycle 0: the start-up's set)."""
    clock = FakeClock()
    io = ScriptedSensors(script)
    first = SensorSet(ImuSample(1, 0.0, 0.0, 0.0, 9.81), EncoderSample(1, 0, 0), 0.0)
    stream = SensorStream(io, first, clock)
    out = []
    for n in range(len(script)):
        io.next_cycle()
        s = stream.due(clock.now + PERIOD)
        out.append((stream.lag, s is not None, stream.missing))
        stream.skipped((skipped or {}).get(n, 0))
    return out


def test_a_late_set_lags_a_period_and_its_successor_catches_up() -> None:
    # cycle 2 gets none (the set in use is a period old); cycle 3 gets it with the next one: 2 periods
    assert lags([[], [1], [], [1, 1], [1]]) == [(0, True, 0), (0, True, 0), (1, False, 1), (0, True, 0),
                                                (0, True, 0)]


def test_the_newest_queued_set_counts_the_periods_of_those_it_drops() -> None:
    # a cycle that started late reads two sets: the newest is a period early (-1), then due again
    assert [lag for lag, *_ in lags([[], [1, 1], [], [1]])] == [0, -1, 0, 0]


def test_a_cycle_after_skipped_ones_reads_the_newest_set_as_due() -> None:
    # an overrun after cycle 1 skipped two cycles: cycle 2's set carries three periods
    assert [lag for lag, *_ in lags([[], [1], [3], [1]], skipped={1: 2})] == [0, 0, 0, 0]


def test_a_lag_that_stays_is_resynchronised() -> None:
    """One set lost, then every set counts 1 period (the counter went wrong, as after 16 lost frames):
    the lag stays 1 until LAG_RESYNC_CYCLES cycles in a row, then is taken as 0."""
    got = [lag for lag, *_ in lags([[], [1], []] + [[1]] * 12)]
    back = 2 + ss.LAG_RESYNC_CYCLES - 1
    assert got[:2] == [0, 0] and set(got[2:back]) == {1} and set(got[back:]) == {0}, got


def test_without_the_resync_the_lag_stays(monkeypatch) -> None:
    """NEGATIVE CONTROL."""
    monkeypatch.setattr(ss, "LAG_RESYNC_CYCLES", 10 ** 6)
    assert set(lag for lag, *_ in lags([[], [1], []] + [[1]] * 12)[2:]) == {1}


def test_missing_counts_cycles_in_a_row_without_a_set() -> None:
    assert [m for *_, m in lags([[], [], [], [1], []])] == [0, 1, 2, 0, 1]
