"""Time and the fixed-rate runner.

One clock interface, ``now()`` and ``sleep_until(t)`` [s], two implementations: :class:`RealClock`
(monotonic, absolute deadlines, optional spin at the end) and :class:`SimClock` (jumps to the deadline:
lock-step runs are deterministic and as fast as the CPU allows). :func:`run_fixed_rate` keeps absolute
deadlines (``next += period``), counts deadline misses, and skips cycles it can no longer make rather
than bursting to catch up; an optional ``phase`` hook slews the deadlines (e.g. to lock onto a sensor's
frames) without giving up absolute scheduling.

Tuning of the calling thread (all optional, measured by ``hil bench``, see docs/timing.md):
:class:`Tuning` and :func:`tuned` (a context manager) apply timer slack (``prctl``), SCHED_FIFO, CPU
affinity and a frozen garbage collector, and restore them afterwards; :class:`TuningError` says clearly
when the OS does not permit one.
"""

from __future__ import annotations

import ctypes
import gc
import math
import os
import time
from collections.abc import Callable, Iterator
from contextlib import contextmanager
from dataclasses import asdict, dataclass, field
from typing import Protocol

from hil.errors import HilError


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
    phase: Callable[[int, float], float] | None = None,
    prealloc: bool = False,
) -> LoopTiming:
    """Run ``cycle(k, t_scheduled) -> keep_going`` every ``period`` [s] on absolute deadlines.

    Stops after ``cycles`` cycles, after ``duration`` [s], when ``cycle`` returns False, or when
    ``should_stop()`` is true. A cycle starting more than one period late is a deadline miss; the
    deadlines it can no longer make are skipped (counted), not run back to back.

    ``phase(k, t_scheduled) -> shift`` [s], called after each cycle, moves all later deadlines by
    ``shift`` (the caller bounds it). ``prealloc`` reserves the timing lists up front (no list growth
    on the hot path; needs ``cycles`` or ``duration``).
    """
    if not period > 0:
        raise ValueError("period must be > 0")
    n_max = cycles if cycles is not None else (math.ceil(duration / period) if duration is not None else None)
    timing = LoopTiming(capacity=n_max or 0, period=period)
    pre = bool(prealloc and n_max)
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
            else:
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
        if pre:
            del scheduled[n:], started[n:], compute[n:]
    return timing


# -- tuning of the calling thread ------------------------------------------------------------------

PR_SET_TIMERSLACK, PR_GET_TIMERSLACK = 29, 30


class TuningError(HilError, OSError):
    """A tuning option the OS does not permit here (e.g. SCHED_FIFO without CAP_SYS_NICE)."""


@dataclass(frozen=True)
class Tuning:
    """Loop tuning: spin [s] before each deadline, timer slack [ns], SCHED_FIFO priority, CPUs, gc freeze.

    ``None`` / 0 / False leaves a setting as the OS has it. :meth:`clock` builds the matching clock.
    """

    spin: float = 0.0
    timer_slack_ns: int | None = None
    fifo_priority: int | None = None
    cpus: tuple[int, ...] | None = None
    gc_freeze: bool = False
    prealloc: bool = False

    def clock(self) -> RealClock:
        """A :class:`RealClock` with this tuning's spin."""
        return RealClock(spin=self.spin)

    def as_dict(self) -> dict[str, object]:
        """The fields as a JSON-friendly dict (``cpus`` a list), as a ``hil bench`` case carries them."""
        d = asdict(self)
        d["cpus"] = list(self.cpus) if self.cpus is not None else None
        return d


# The best measured tuning on this project's machine (docs/timing.md): a short spin to the deadline
# (yielding the GIL), 1 ns timer slack, the gc frozen, records preallocated. No SCHED_FIFO or pinning:
# they need privileges or a free core and did not remove the stalls, which are below the OS.
BEST_TUNING = Tuning(spin=200e-6, timer_slack_ns=1, gc_freeze=True, prealloc=True)


def _libc() -> ctypes.CDLL:
    return ctypes.CDLL(None, use_errno=True)


def timer_slack_ns() -> int:
    """The calling thread's timer slack [ns] (``prctl(PR_GET_TIMERSLACK)``); -1 where unknown."""
    try:
        return int(_libc().prctl(PR_GET_TIMERSLACK, 0, 0, 0, 0))
    except (OSError, AttributeError):
        return -1


def set_timer_slack(ns: int) -> int:
    """Set the calling thread's timer slack [ns] (threads it starts inherit it); returns the old value."""
    old = timer_slack_ns()
    try:
        rc = _libc().prctl(PR_SET_TIMERSLACK, int(ns), 0, 0, 0)
    except (OSError, AttributeError) as err:
        raise TuningError(f"timer slack: prctl unavailable ({err})") from err
    if rc != 0:
        raise TuningError(f"timer slack {ns} ns: prctl failed: {os.strerror(ctypes.get_errno())}")
    return old


def set_fifo(priority: int) -> tuple[int, int]:
    """SCHED_FIFO at ``priority`` (1-99) for the calling thread; returns the old (policy, priority)."""
    if not hasattr(os, "sched_setscheduler"):
        raise TuningError("SCHED_FIFO: not supported on this OS")
    lo, hi = os.sched_get_priority_min(os.SCHED_FIFO), os.sched_get_priority_max(os.SCHED_FIFO)
    if not lo <= priority <= hi:
        raise TuningError(f"SCHED_FIFO priority {priority} outside {lo}..{hi}")
    old = (os.sched_getscheduler(0), os.sched_getparam(0).sched_priority)
    try:
        os.sched_setscheduler(0, os.SCHED_FIFO, os.sched_param(priority))
    except PermissionError as err:
        raise TuningError(f"SCHED_FIFO priority {priority} not permitted: run as root, grant CAP_SYS_NICE "
                          f"(setcap cap_sys_nice+ep) or raise RLIMIT_RTPRIO ({err.strerror})") from err
    return old


def set_affinity(cpus: tuple[int, ...]) -> set[int]:
    """Pin the calling thread (and threads it starts later) to ``cpus``; returns the old set."""
    if not hasattr(os, "sched_setaffinity"):
        raise TuningError("CPU affinity: not supported on this OS")
    old = os.sched_getaffinity(0)
    try:
        os.sched_setaffinity(0, set(cpus))
    except (OSError, ValueError) as err:
        raise TuningError(f"CPU affinity {sorted(cpus)} not permitted or no such CPU "
                          f"(allowed: {sorted(old)}): {err}") from err
    return old


@contextmanager
def tuned(t: Tuning) -> Iterator[Tuning]:
    """Apply ``t`` to the calling thread for the ``with`` block, then restore what was there before.

    Raises :class:`TuningError` (before changing anything else) when an option is not permitted.
    """
    undo: list[Callable[[], None]] = []
    try:
        if t.cpus is not None:
            old_cpus = set_affinity(t.cpus)
            undo.append(lambda: os.sched_setaffinity(0, old_cpus))
        if t.timer_slack_ns is not None:
            old_slack = set_timer_slack(t.timer_slack_ns)
            undo.append(lambda: set_timer_slack(old_slack) if old_slack > 0 else None)
        if t.fifo_priority is not None:
            old_policy, old_prio = set_fifo(t.fifo_priority)
            undo.append(lambda: os.sched_setscheduler(0, old_policy, os.sched_param(old_prio)))
        if t.gc_freeze:
            was_enabled = gc.isenabled()
            gc.collect()
            gc.freeze()  # everything alive now is never scanned again
            gc.disable()  # and nothing allocated in the run triggers a collection
            undo.append(lambda: (gc.unfreeze(), gc.enable() if was_enabled else None))
        yield t
    finally:
        for fn in reversed(undo):
            try:
                fn()
            except OSError:
                pass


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
