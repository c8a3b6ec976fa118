"""SIGINT and SIGTERM as a clean stop, for every long command.

Inside :func:`stop_signals` both signals set a :class:`StopFlag` (a loop that polls it ends where it
chooses) and, with ``raise_=True``, the first one raises :class:`Interrupted` (a ``KeyboardInterrupt``, so
``finally`` blocks run and children are ended by PID) in the main thread. A second signal while the command
cleans up only sets the flag again: the clean-up is not cut short. The previous handlers come back on exit.

The convention for all commands (README, "Exit codes"): a command stopped by SIGINT or SIGTERM prints what
it has, marked ``"partial": true`` (a ``partial: ...`` line in text), leaves no child process, and exits 0.
"""

from __future__ import annotations

import signal
from collections.abc import Iterator
from contextlib import contextmanager
from dataclasses import dataclass
from types import FrameType

STOP_SIGNALS = (signal.SIGINT, signal.SIGTERM)


class Interrupted(KeyboardInterrupt):
    """The command was stopped by a signal; ``signal`` is its name (``"SIGINT"``, ``"SIGTERM"``)."""

    def __init__(self, name: str) -> None:
        super().__init__(name)
        self.signal = name


@dataclass
class StopFlag:
    """Set by the first stop signal: ``name`` is that signal's name, None until one came."""

    name: str | None = None
    raising: bool = True

    def is_set(self) -> bool:
        """Whether a stop signal came."""
        return self.name is not None

    @contextmanager
    def held(self) -> Iterator[None]:
        """Inside: a stop signal is noted, not raised; on leaving, :class:`Interrupted` if one came. For a step
        that must not be cut in two, such as starting a child process whose PID is needed to end it."""
        was = self.raising
        self.raising = False
        try:
            yield
        finally:
            self.raising = was
        if was and self.name is not None:
            raise Interrupted(self.name)

    def finish(self) -> None:
        """The work is over: a signal from now on sets the flag but raises nothing (the output completes)."""
        self.raising = False


def interrupted_by(err: BaseException) -> str:
    """The signal name of an :class:`Interrupted`; ``"SIGINT"`` for a plain ``KeyboardInterrupt``."""
    return getattr(err, "signal", "SIGINT")


@contextmanager
def stop_signals(*, raise_: bool = True) -> Iterator[StopFlag]:
    """SIGINT and SIGTERM set the yielded flag (and, with ``raise_``, the first raises :class:`Interrupted`)
    while the block runs; the handlers before it are restored after it."""
    flag = StopFlag()

    def handle(signum: int, frame: FrameType | None) -> None:
        first = flag.name is None
        if first:
            flag.name = signal.Signals(signum).name
        if raise_ and first and flag.raising:
            raise Interrupted(flag.name)

    previous = {sig: signal.signal(sig, handle) for sig in STOP_SIGNALS}
    try:
        yield flag
    finally:
        for sig, old in previous.items():
            signal.signal(sig, old)
