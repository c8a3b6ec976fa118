"""The fixed-rate runner: read -> update -> write every period on absolute deadlines.

:func:`run_fixed_rate` keeps absolute deadlines (``next += period``), counts deadline misses, and skips
cycles it can no longer make rather than bursting to catch up; an optional ``phase`` hook
(:func:`phase_lock`) slews the deadlines (e.g. to lock onto a sensor's frames) without giving up
absolute scheduling. The clock is passed in (:mod:`hil.timing.clock`).
"""

from __future__ import annotations

import math
import time
from collections.abc import Callable
from dataclasses import dataclass, field

from hil.timing.clock import Clock


@dataclass
class LoopTiming:
    """Per-cycle timing of a run, preallocated: scheduled start, actual start, compute [s]."""

    capacity: int
    period: float
    scheduled: list[float] = field(default_factory=list)
    started: list[float] = field(default_factory=list)
    compute: list[float] = field(default_factory=list)
    misses: int = 0
    skipped: int = 0
    count: int = 0  # cycles run, also when the per-cycle lists are not kept

    @property
    def cycles(self) -> int:
        """Cycles run."""
        return max(self.count, len(self.scheduled))

    def lateness(self) -> list[float]:
        """Actual minus scheduled start of each cycle [s]."""
        return [a - s for a, s in zip(self.started, self.scheduled)]


def run_fixed_rate(
    clock: Clock,
    period: float,
    cycle: Callable[[int, float], bool],
    *,
    cycles: int | None = None,
    duration: float | None = None,
    t0: float | None = None,
    should_stop: Callable[[], bool] | None = None,
    cpu_time: Callable[[], float] = time.perf_counter,
    phase: Callable[[int, float], float] | None = None,
    prealloc: bool = False,
    keep: bool = True,
) -> LoopTiming:
    """Run ``cycle(k, t_scheduled) -> keep_going`` every ``period`` [s] on absolute deadlines.

    Stops after ``cycles`` cycles, after ``duration`` [s], when ``cycle`` returns False, or when
    ``should_stop()`` is true. A cycle starting more than one period late is a deadline miss; the
    deadlines it can no longer make are skipped (counted), not run back to back.

    ``phase(k, t_scheduled) -> shift`` [s], called after each cycle, moves all later deadlines by
    ``shift`` (the caller bounds it). ``prealloc`` reserves the timing lists up front (no list growth
    on the hot path; needs ``cycles`` or ``duration``). ``keep=False`` keeps only the counts, not the
    per-cycle lists (memory stays flat over runs of hours).
    """
    if not period > 0:
        raise ValueError("period must be > 0")
    n_max = cycles if cycles is not None else (math.ceil(duration / period) if duration is not None else None)
    timing = LoopTiming(capacity=n_max or 0, period=period)
    pre = bool(prealloc and n_max and keep)
    if pre:  # written by index, trimmed at the end: no list growth inside the loop
        timing.scheduled, timing.started, timing.compute = [0.0] * n_max, [0.0] * n_max, [0.0] * n_max
    scheduled, started, compute = timing.scheduled, timing.started, timing.compute
    n = 0
    start = clock.now() if t0 is None else t0
    deadline = start
    k = 0
    try:
        while n_max is None or k < n_max:
            if should_stop is not None and should_stop():
                break
            clock.sleep_until(deadline)
            now = clock.now()
            c0 = cpu_time()
            keep_going = cycle(k, deadline)
            c1 = cpu_time()
            if pre:
                scheduled[n], started[n], compute[n] = deadline, now, c1 - c0
            elif keep:
                scheduled.append(deadline)
                started.append(now)
                compute.append(c1 - c0)
            n += 1
            late = now - deadline
            if late > period:
                timing.misses += 1
            if phase is not None:
                deadline += phase(k, deadline)
            k += 1
            deadline += period
            after = clock.now()
            if after > deadline + period:  # we cannot make the next deadline(s): skip them
                skip = math.floor((after - deadline) / period)
                deadline += skip * period
                timing.skipped += skip
                k += skip if n_max is not None else 0
            if not keep_going:
                break
    finally:
        timing.count = n
        if pre:
            del scheduled[n:], started[n:], compute[n:]
    return timing


def phase_lock(source: Callable[[], float | None], period: float, lead: float, *, gain: float = 0.5,
               max_step: float = 10e-6) -> Callable[[int, float], float]:
    """A ``phase`` hook for :func:`hil.timing.run_fixed_rate`: keep each deadline ``lead`` [s] after a frame.

    ``source()`` gives the arrival time [s] of the newest encoder frame (None before the first). The
    error, wrapped into a half period either way, is corrected by ``gain`` per cycle, at most
    ``max_step`` [s] per cycle, so one late frame barely moves the schedule.
    """

    def shift(k: int, deadline: float) -> float:
        a = source()
        if a is None:
            return 0.0
        e = (deadline - a - lead + period / 2) % period - period / 2
        return max(-max_step, min(max_step, -gain * e))

    return shift
