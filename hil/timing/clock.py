"""Time: one clock interface, ``now()`` and ``sleep_until(t)`` [s], two implementations.

:class:`RealClock` (monotonic, absolute deadlines, optional spin at the end) and :class:`SimClock`
(jumps to the deadline: lock-step runs are deterministic and as fast as the CPU allows). Nothing in the
controller or the rig reads the wall clock directly; :func:`wall_offset` is the one conversion between a
loop clock and the wall-clock stamps that python-can backends put on frames.
"""

from __future__ import annotations

import os
import time
from collections.abc import Callable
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
    """CLOCK_MONOTONIC; sleeps to absolute deadlines, the last ``spin`` seconds busy-waiting.

    With ``yield_gil`` (default) the spin calls ``os.sched_yield()``, which releases the GIL: another
    thread of the process (an in-process rig, a receiver) still runs during the spin instead of
    waiting up to the 5 ms GIL switch interval.
    """

    def __init__(self, spin: float = 0.0, *, yield_gil: bool = True) -> None:
        self.spin = spin
        self.yield_gil = yield_gil
        self.now = time.perf_counter  # CLOCK_MONOTONIC on Linux; bound for speed

    def sleep_until(self, t: float) -> None:
        """Sleep to ``t - spin``, then spin to ``t``.

        A deadline already past still yields the GIL once (``sleep(0)``): a loop catching up after a
        stall must not run its cycles back to back while another thread of the process (an in-process
        rig) waits to run.
        """
        remaining = t - self.now() - self.spin
        if remaining > 0:
            time.sleep(remaining)
        elif self.yield_gil:
            time.sleep(0)
        if self.spin > 0:
            now = self.now
            if self.yield_gil:
                yield_ = os.sched_yield
                while now() < t:
                    yield_()
            else:
                while now() < t:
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


def wall_offset(now: Callable[[], float]) -> float:
    """Wall time (``time.time``, the stamp python-can backends give) minus ``now()`` [s], best of 5 reads."""
    best, offset = float("inf"), 0.0
    for _ in range(5):
        a = now()
        w = time.time()
        b = now()
        if b - a < best:
            best, offset = b - a, w - (a + b) / 2
    return offset
