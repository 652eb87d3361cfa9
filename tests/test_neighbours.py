"""comms.neighbours (pure staleness table + validator), comms.remote's pure parts and the remote's keys."""
from __future__ import annotations

import math

import numpy as np
import pytest

from comms import messages as m
from comms.messages import Beacon, Reference, SafetyMode
from comms.neighbours import BeaconValidator, NeighbourTable
from comms.remote import (ReferenceIntegrator, ReferenceScript, integrate_reference, lockstep_schedule,
                          scripted_updates)
from tools.cmd_remote import apply_key

T = 0.02  # beacon period [s]


def bc(rid: str, seq: int, x: float = 0.0) -> Beacon:
    return Beacon(0.0, rid, seq, x, 0.0, 0.0, 0.0, SafetyMode.BALANCING)


def test_staleness_and_recovery() -> None:
    t = NeighbourTable(["A", "C"], T)
    assert t.missing(0.0) == ["A", "C"] and t.degraded(0.0) and t.isolated(0.0)
    assert t.update(bc("A", 1), 0.0) and t.update(bc("C", 1), 0.0)
    assert not t.degraded(0.0)
    assert not t.update(bc("B", 1), 0.0)  # not a neighbour: ignored
    assert list(t.fresh(0.0)) == ["A", "C"]
    # C keeps publishing, A goes silent.
    for k in range(1, 10):
        t.update(bc("C", 1 + k), k * T)
        expect_missing = ["A"] if k * T > 3 * T + 1e-12 else []
        assert t.missing(k * T) == expect_missing, k
    assert t.degraded(9 * T) and list(t.fresh(9 * T)) == ["C"] and not t.isolated(9 * T)
    # exactly at 3 periods it is still fresh, just past it it is gone
    assert "A" not in t.missing(3 * T) and "A" in t.missing(3 * T + 1e-9)
    # A returns
    t.update(bc("A", 50), 10 * T)
    assert not t.degraded(10 * T) and t.fresh(10 * T)["A"].seq == 50
    assert t.age_s("A", 11 * T) == pytest.approx(T)
    t.forget("A")
    assert t.missing(10 * T) == ["A"]


def test_no_neighbours_is_isolated_not_degraded() -> None:
    t = NeighbourTable([], T)
    assert not t.degraded(1.0) and t.isolated(1.0)


def test_validator_counts_every_reason_and_never_raises() -> None:
    v = BeaconValidator(["A", "B"])
    key = m.beacon_key("f", "A")
    good = m.encode_beacon(bc("A", 5))
    assert v.accept(key, good, 0.0) is not None
    assert v.accept(key, good, 0.01) is None                                  # repeated
    assert v.accept(key, m.encode_beacon(bc("A", 4)), 0.02) is None           # backwards
    assert v.accept(key, b"garbage", 0.03) is None                            # decode
    assert v.accept(key, good[:2] + b"\x07" + good[3:], 0.04) is None         # version
    assert v.accept(key, m.BEACON_STRUCT.pack(b"DB", 1, 1, 0.0, 9, b"A", math.nan, 0, 0, 0, 1), 0.05) is None
    assert v.accept(m.beacon_key("f", "B"), m.encode_beacon(bc("A", 6)), 0.06) is None  # sender mismatch
    assert v.accept(m.beacon_key("f", "C"), m.encode_beacon(bc("C", 1)), 0.07) is None  # not expected
    assert v.accept(key, None, 0.08) is None  # type: ignore[arg-type]
    assert v.counts["sequence"] == 2
    for reason in ("decode", "version", "non_finite", "sender_mismatch", "unexpected"):
        assert v.counts[reason] >= 1, reason
    assert v.accepted == 1
    assert v.accept(key, m.encode_beacon(bc("A", 6)), 0.1) is not None


def test_validator_restart() -> None:
    key = m.beacon_key("f", "A")
    v = BeaconValidator(restart_after_s=0.06)
    assert v.accept(key, m.encode_beacon(bc("A", 100)), 0.0)
    assert v.accept(key, m.encode_beacon(bc("A", 0)), 0.05) is None  # too soon: backwards
    assert v.accept(key, m.encode_beacon(bc("A", 0)), 0.2) is not None  # silent long enough: a restart
    assert v.counts["restart"] == 1
    v.forget("A")
    assert v.accept(key, m.encode_beacon(bc("A", 0)), 0.21) is not None


# ------------------------------------------------------------------ reference (pure)

def test_reference_script_paper_profile() -> None:
    s = ReferenceScript([(0.0, 0.5), (10.0, -0.5)])
    assert s(0.0) == (0.0, 0.5)
    assert s(10.0) == (5.0, -0.5)
    assert s(12.0) == (4.0, -0.5)
    x, v = s(np.linspace(0, 20, 5))
    np.testing.assert_allclose(x, [0.0, 2.5, 5.0, 2.5, 0.0])
    np.testing.assert_allclose(v, [0.5, 0.5, -0.5, -0.5, -0.5])


def test_reference_script_late_start_and_offset() -> None:
    s = ReferenceScript([(2.0, 1.0)], x0_m=1.0)
    assert s(-1.0) == (1.0, 0.0) and s(1.0) == (1.0, 0.0) and s(3.0) == (2.0, 1.0)
    assert s.change_times_s == [0.0, 2.0]
    with pytest.raises(ValueError):
        ReferenceScript([(1.0, 0.0), (1.0, 1.0)])


def test_reference_integrator() -> None:
    it = ReferenceIntegrator()
    assert it.at(0.0) is None
    assert it.update(Reference(100.0, 1, 2.0, 0.5), rx_s=10.0)
    assert it.at(12.0) == pytest.approx((3.0, 0.5))
    assert it.at(9.0) == pytest.approx((2.0, 0.5))           # never integrates backwards
    assert not it.update(Reference(101.0, 1, 9.0, 0.0), 11.0)  # repeated seq ignored
    assert it.update(Reference(101.0, 2, 3.0, -0.5), 12.0)
    assert it.at(14.0) == pytest.approx((2.0, -0.5))
    s = ReferenceIntegrator(anchor="sender", max_horizon_s=1.0)
    s.update(Reference(100.0, 0, 0.0, 1.0, 0.5), 5.0)
    assert s.at(101.0) == pytest.approx((1.25, 1.5))
    assert s.at(150.0) == pytest.approx((1.25, 1.5))
    assert integrate_reference(Reference(0.0, 0, 1.0, 2.0), 0.5) == (2.0, 2.0)


def test_integrator_follows_script_between_aperiodic_updates() -> None:
    s = ReferenceScript([(0.0, 0.5), (3.0, -0.5), (5.0, 0.2)])
    sends = scripted_updates(s, 8.0, seed=3)
    it = ReferenceIntegrator()
    for k, t in enumerate(sends):
        x, v = s(t)
        it.update(Reference(t, k, x, v), rx_s=t)
        nxt = sends[k + 1] if k + 1 < len(sends) else 8.0
        for tq in np.linspace(t, nxt, 7)[:-1]:
            assert it.at(tq) == pytest.approx(s(tq), abs=1e-9)


def test_scripted_updates_aperiodic_and_seeded() -> None:
    s = ReferenceScript([(0.0, 0.5), (10.0, -0.5)])
    a = scripted_updates(s, 20.0, seed=1)
    assert a == scripted_updates(s, 20.0, seed=1) and a != scripted_updates(s, 20.0, seed=2)
    assert 10.0 in a and a[0] == 0.0
    gaps = np.diff(a)
    assert gaps.max() <= 0.5 + 1e-12 and gaps.min() > 0
    assert len(set(np.round(gaps, 6))) > 10  # jittered, not periodic


def test_lockstep_schedule_sends_t0_and_each_change_within_the_run() -> None:
    s = ReferenceScript([(1.0, 0.5), (3.0, -0.5), (9.0, 0.2)], x0_m=2.0)
    sched = lockstep_schedule(s, 5.0)
    assert [t for t, _, _ in sched] == [0.0, 1.0, 3.0]  # 9.0 is past the run
    assert sched[0] == (0.0, 2.0, 0.0) and sched[2] == pytest.approx((3.0, 3.0, -0.5))


def test_apply_key() -> None:
    assert apply_key("+", 0.0, 1.0) == (pytest.approx(0.1), False)
    assert apply_key("-", 0.0, 1.0) == (pytest.approx(-0.1), False)
    assert apply_key("+", 1.0, 1.0) == (1.0, False)
    assert apply_key(" ", 0.7, 1.0) == (0.0, False)
    assert apply_key("s", 0.7, 1.0) == (0.0, False)
    assert apply_key("q", 0.7, 1.0) == (0.7, True)
    assert apply_key("x", 0.7, 1.0) == (0.7, False)
