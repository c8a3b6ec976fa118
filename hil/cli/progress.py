"""A status line on stderr for long work: what runs, n/N, elapsed, time left.

On a terminal the line is redrawn in place (once a second, and at each step); on anything else it is off,
unless forced (``--progress``, or ``HIL_PROGRESS=1`` in the environment), then it prints whole lines, at
each step and every ``every`` seconds. ``--quiet`` turns it off always. Used by ``hil faults``, ``hil
bench`` and the robustness sweep.
"""

from __future__ import annotations

import argparse
import os
import sys
import threading
import time
from collections.abc import Callable
from typing import TextIO

from hil.app.status import write_line

FORCE_ENV = "HIL_PROGRESS"  # "1": on even when stderr is not a terminal


def add_progress_arguments(p: argparse.ArgumentParser) -> None:
    """``--quiet`` (no status line) and ``--progress`` (a status line even when stderr is not a terminal)."""
    g = p.add_mutually_exclusive_group()
    g.add_argument("--quiet", action="store_true", help="no progress line on stderr")
    g.add_argument("--progress", action="store_true", help="progress lines on stderr even when it is not a terminal")


def progress_wanted(args: argparse.Namespace, stream: TextIO | None = None) -> bool:
    """Whether ``args`` (``--quiet``/``--progress``), the environment and ``stream`` ask for a status line."""
    stream = sys.stderr if stream is None else stream
    if getattr(args, "quiet", False):
        return False
    if getattr(args, "progress", False) or os.environ.get(FORCE_ENV) == "1":
        return True
    return stream.isatty()


def _duration(s: float) -> str:
    s = max(0.0, s)
    return f"{s:.0f} s" if s < 120 else f"{s // 60:.0f} min {s % 60:02.0f} s"


class Progress:
    """``total`` steps of ``task``; :meth:`step` at the start of each, :meth:`close` at the end.

    Time left: the mean time of the finished steps times the steps still to run (``expected_s``, the
    whole task's expected length [s], until one finished). Disabled, every method does nothing.
    """

    def __init__(
        self,
        task: str,
        total: int,
        *,
        enabled: bool,
        stream: TextIO | None = None,
        every: float = 1.0,
        expected_s: float | None = None,
        clock: Callable[[], float] = time.monotonic,
    ) -> None:
        self.task, self.total, self.enabled = task, total, enabled
        self.stream = sys.stderr if stream is None else stream
        self.tty = enabled and self.stream.isatty()
        self.every, self.expected_s, self.clock = every, expected_s, clock
        self.t0 = clock()
        self.done, self.what = 0, ""
        self._lock = threading.Lock()
        self._gone = False  # the stream failed (a terminal that went away): no more lines
        self._stop = threading.Event()
        self._ticker: threading.Thread | None = None
        if enabled:
            self._ticker = threading.Thread(target=self._tick, name="progress", daemon=True)
            self._ticker.start()

    def __enter__(self) -> Progress:
        return self

    def __exit__(self, *exc: object) -> None:
        self.close()

    def line(self) -> str:
        """The status line as it reads now."""
        elapsed = self.clock() - self.t0
        if self.done:
            left = f"~{_duration(elapsed / self.done * (self.total - self.done))} left"
        elif self.expected_s is not None:
            left = f"~{_duration(self.expected_s - elapsed)} left"
        else:
            left = "time left unknown"
        n = min(self.done + 1, self.total)
        return f"{self.task} {n}/{self.total}: {self.what or 'starting'} ({_duration(elapsed)} elapsed, {left})"

    def _show(self) -> None:
        with self._lock:
            if self._gone:
                return
            text = self.line()
            self._gone = not write_line(self.stream, "\r\x1b[2K" + text if self.tty else text + "\n")

    def _tick(self) -> None:
        while not self._stop.wait(self.every):
            self._show()

    def step(self, what: str) -> None:
        """Step ``what`` starts (the one before it finished)."""
        if not self.enabled:
            return
        if self.what:
            self.done += 1
        self.what = what
        self._show()

    def update(self, done: int, what: str) -> None:
        """``done`` of the steps have finished and ``what`` is running now (work whose steps finish out of
        order, such as runs on a pool)."""
        if not self.enabled:
            return
        self.done, self.what = min(done, self.total), what
        self._show()

    def close(self) -> None:
        """The work ended (done or stopped): stop the ticker and end the line."""
        if not self.enabled:
            return
        self._stop.set()
        if self._ticker is not None:
            self._ticker.join(timeout=2.0)
        if self.tty and not self._gone:
            with self._lock:
                write_line(self.stream, "\n")
