"""Tuning of the calling thread (all optional, measured by ``hil bench``, see docs/timing.md).

:class:`Tuning` and :func:`tuned` (a context manager) apply timer slack (``prctl``), SCHED_FIFO, CPU
affinity and a frozen garbage collector, and restore them afterwards; :class:`TuningError` says clearly
when the OS does not permit one. A :class:`Tuning` has one form everywhere: the dataclass, its
:meth:`Tuning.as_dict` / :meth:`Tuning.from_dict` for a JSON case, and :meth:`Tuning.to_argv` for the
command line of a child process (``hil run``'s and ``firmware-sim``'s options).
"""

from __future__ import annotations

import ctypes
import gc
import os
from collections.abc import Callable, Iterator
from contextlib import contextmanager
from dataclasses import asdict, dataclass
from typing import Any

from hil.errors import HilError
from hil.timing.clock import RealClock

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

    @classmethod
    def from_dict(cls, d: dict[str, Any]) -> Tuning:
        """The inverse of :meth:`as_dict`."""
        d = dict(d)
        d["cpus"] = tuple(d["cpus"]) if d.get("cpus") is not None else None
        return cls(**d)

    def thread_argv(self) -> list[str]:
        """The thread settings (timer slack, SCHED_FIFO, CPUs) as the command-line options every long-running
        command takes (``hil run``, ``firmware-sim``), for starting a child process with them."""
        out = []
        if self.timer_slack_ns is not None:
            out += ["--timer-slack-ns", str(self.timer_slack_ns)]
        if self.fifo_priority is not None:
            out += ["--fifo", str(self.fifo_priority)]
        if self.cpus:
            out += ["--cpu", ",".join(map(str, self.cpus))]
        return out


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
