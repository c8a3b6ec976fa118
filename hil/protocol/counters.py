"""Rolling-counter bookkeeping shared by both ends of a frame stream."""

from __future__ import annotations

from dataclasses import dataclass


@dataclass
class RollingCounter:
    """Checks a received rolling counter of ``bits`` bits.

    A frame is accepted when the counter advanced by 1..``max_gap`` (gap - 1 frames were lost);
    a repeat (advance 0), a late frame (behind the last one by at most ``max_gap``: duplicated or
    reordered) or a larger jump is rejected. The first frame, and the first after :meth:`reset`, is
    always accepted. With ``follow_jumps`` a jump resynchronises the counter (the jumping frame still
    does not count, the next one does): one corrupted counter or a restarted sender costs one frame.
    """

    bits: int
    max_gap: int = 1
    last: int | None = None
    lost: int = 0
    follow_jumps: bool = False

    @property
    def modulo(self) -> int:
        """2 ** bits."""
        return 1 << self.bits

    def advance(self, value: int) -> int:
        """Steps from the last accepted counter to ``value`` (0 .. modulo-1); None-safe."""
        if self.last is None:
            return 1
        return (value - self.last) % self.modulo

    def check(self, value: int) -> str:
        """``ok``, ``repeat``, ``late`` or ``jump``; on ``ok`` the counter is taken and lost frames added up."""
        step = self.advance(value)
        if step == 0:
            return "repeat"
        if step > self.max_gap:
            if step >= self.modulo - self.max_gap:
                return "late"
            if self.follow_jumps:
                self.last = value
            return "jump"
        self.lost += step - 1
        self.last = value
        return "ok"

    def reset(self) -> None:
        """Forget the last counter (after a restart of the sender)."""
        self.last = None


def next_counter(value: int, bits: int) -> int:
    """The counter after ``value``, wrapping at 2 ** bits."""
    return (value + 1) % (1 << bits)
