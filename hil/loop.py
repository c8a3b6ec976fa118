"""Time and the fixed-rate runner.

One clock interface, ``now()`` and ``sleep_until(t)`` [s], two implementations: :class:`RealClock`
(monotonic, absolute deadlines, optional spin at the end) and :class:`SimClock` (jumps to the deadline:
lock-step runs are deterministic and as fast as the CPU allows). :func:`run_fixed_rate` keeps absolute
deadlines (``next += period``), counts deadline misses, and skips cycles it can no longer make rather
than bursting to catch up.
"""

from __future__ import annotations

import math
import time
from collections.abc import Callable
from dataclasses import dataclass, field
from typing import Protocol


class Clock(Protocol):
    """What the loop needs of time."""

    def now(self) -> float:
        """Seconds on this clock."""
        ...

    def sleep_until(self, t: float) -> None:
        """Return at (not before) time ``t``, or at once if ``t`` has passed."""
        ...


class RealClock:
    """CLOCK_MONOTONIC; sleeps to absolute deadlines, the last ``spin`` seconds busy-waiting."""

    def __init__(self, spin: float = 0.0) -> None:
        self.spin = spin
        self.now = time.perf_counter  # CLOCK_MONOTONIC on Linux; bound for speed

    def sleep_until(self, t: float) -> None:
        """Sleep to ``t - spin``, then spin to ``t``."""
        remaining = t - self.now() - self.spin
        if remaining > 0:
            time.sleep(remaining)
        if self.spin > 0:
            while self.now() < t:
                pass


class SimClock:
    """Simulated time: ``sleep_until`` jumps straight to the deadline."""

    def __init__(self, t0: float = 0.0) -> None:
        self.t = t0

    def now(self) -> float:
        """The simulated time [s]."""
        return self.t

    def sleep_until(self, t: float) -> None:
        """Advance to ``t`` (never backwards)."""
        if t > self.t:
            self.t = t

    def advance(self, dt: float) -> None:
        """Let ``dt`` seconds pass (e.g. modelled compute time)."""
        self.t += dt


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

    @property
    def cycles(self) -> int:
        """Cycles run."""
        return len(self.scheduled)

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
) -> LoopTiming:
    """Run ``cycle(k, t_scheduled) -> keep_going`` every ``period`` [s] on absolute deadlines.

    Stops after ``cycles`` cycles, after ``duration`` [s], when ``cycle`` returns False, or when
    ``should_stop()`` is true. A cycle starting more than one period late is a deadline miss; the
    deadlines it can no longer make are skipped (counted), not run back to back.
    """
    if not period > 0:
        raise ValueError("period must be > 0")
    n_max = cycles if cycles is not None else (math.ceil(duration / period) if duration is not None else None)
    timing = LoopTiming(capacity=n_max or 0, period=period)
    start = clock.now() if t0 is None else t0
    deadline = start
    k = 0
    while n_max is None or k < n_max:
        if should_stop is not None and should_stop():
            break
        clock.sleep_until(deadline)
        now = clock.now()
        c0 = cpu_time()
        keep_going = cycle(k, deadline)
        c1 = cpu_time()
        timing.scheduled.append(deadline)
        timing.started.append(now)
        timing.compute.append(c1 - c0)
        late = now - deadline
        if late > period:
            timing.misses += 1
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
    return timing
