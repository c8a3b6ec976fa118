"""Tests of the fixed-rate runner and its tuning (deterministic on SimClock; no timed assertions)."""

from __future__ import annotations

import gc
import itertools
import os

import pytest

from hil.timing import (
    LoopTiming,
    RealClock,
    SimClock,
    Tuning,
    TuningError,
    run_fixed_rate,
    set_fifo,
    timer_slack_ns,
    tuned,
)

P = 1e-3


def test_absolute_deadlines_no_drift():
    timing = run_fixed_rate(SimClock(), P, lambda k, t: True, cycles=1000)
    assert timing.cycles == 1000
    assert timing.scheduled[-1] == pytest.approx(999 * P, abs=1e-9)
    assert timing.misses == 0 and timing.skipped == 0
    assert max(timing.lateness()) == 0.0


def test_overrun_skips_instead_of_bursting():
    clock = SimClock()

    def cycle(k, t):
        if k == 3:
            clock.advance(3.5 * P)
        return True

    timing = run_fixed_rate(clock, P, cycle, cycles=20)
    assert timing.skipped == 2  # 4P and 5P; the next cycle starts at 6.5P
    starts = timing.started
    assert all(b - a >= P * 0.4 for a, b in itertools.pairwise(starts))  # never back to back


def test_prealloc_gives_the_same_timing():
    a = run_fixed_rate(SimClock(), P, lambda k, t: True, cycles=500)
    b = run_fixed_rate(SimClock(), P, lambda k, t: True, cycles=500, prealloc=True)
    assert a.scheduled == b.scheduled and a.started == b.started and len(b.compute) == 500


def test_prealloc_trims_when_stopped_early():
    b = run_fixed_rate(SimClock(), P, lambda k, t: k < 9, cycles=500, prealloc=True)
    assert b.cycles == 10 and len(b.started) == 10 and len(b.compute) == 10


def test_phase_hook_shifts_later_deadlines():
    timing = run_fixed_rate(SimClock(), P, lambda k, t: True, cycles=5, phase=lambda k, t: 10e-6)
    gaps = [b - a for a, b in zip(timing.scheduled, timing.scheduled[1:])]
    assert gaps == pytest.approx([P + 10e-6] * 4)


def test_existing_api_unchanged():
    timing = run_fixed_rate(SimClock(), P, lambda k, t: True, duration=0.01)
    assert isinstance(timing, LoopTiming) and timing.cycles == 10
    assert RealClock().spin == 0.0


def test_tuning_gc_freeze_restores():
    was = gc.isenabled()
    with tuned(Tuning(gc_freeze=True)):
        assert not gc.isenabled()
    assert gc.isenabled() == was


def test_timer_slack_set_and_restored():
    before = timer_slack_ns()
    if before < 0:
        pytest.skip("no prctl here")
    with tuned(Tuning(timer_slack_ns=1)):
        assert timer_slack_ns() == 1
    assert timer_slack_ns() == before


def test_affinity_set_and_restored_and_bad_cpu_is_clear():
    before = os.sched_getaffinity(0)
    cpu = max(before)
    with tuned(Tuning(cpus=(cpu,))):
        assert os.sched_getaffinity(0) == {cpu}
    assert os.sched_getaffinity(0) == before
    with pytest.raises(TuningError, match="CPU affinity"), tuned(Tuning(cpus=(4096,))):
        pass


def test_fifo_priority_out_of_range_is_clear():
    with pytest.raises(TuningError, match="outside"):
        set_fifo(1000)


def test_fifo_not_permitted_is_a_clear_error(monkeypatch):
    def refuse(*a):
        raise PermissionError(1, "Operation not permitted")

    monkeypatch.setattr(os, "sched_setscheduler", refuse)
    with pytest.raises(TuningError, match="CAP_SYS_NICE"):
        set_fifo(10)
