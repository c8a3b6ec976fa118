"""Rolling counters: accept advances of 1..max_gap, reject repeats and jumps, count what was lost."""

from hypothesis import given
from hypothesis import strategies as st

from hil.protocol import RollingCounter, next_counter


def test_advances_repeats_and_jumps():
    c = RollingCounter(bits=4, max_gap=3)
    assert c.check(14) == "ok"
    assert c.check(15) == "ok"
    assert c.check(1) == "ok"  # wrapped past 0: one frame lost
    assert c.lost == 1
    assert c.check(1) == "repeat"
    assert c.check(9) == "jump"
    assert c.last == 1


@given(st.integers(1, 8), st.integers(0, 255))
def test_next_counter_always_passes(bits, start):
    start %= 1 << bits
    c = RollingCounter(bits=bits, max_gap=1)
    c.check(start)
    assert c.check(next_counter(start, bits)) == "ok"
    assert c.lost == 0


def test_a_frame_behind_the_last_one_is_late_not_a_jump():
    c = RollingCounter(bits=8, max_gap=10)
    c.check(100)
    assert c.check(98) == "late"
    assert c.check(160) == "jump"
    assert c.last == 100


def test_a_counter_that_follows_jumps_takes_the_frame_after_a_jump():
    c = RollingCounter(bits=4, max_gap=3, follow_jumps=True)
    c.check(1)
    assert c.check(9) == "jump"  # the jumping frame does not count...
    assert c.check(10) == "ok" and c.lost == 0  # ...the next one does
    assert c.check(7) == "late" and c.last == 10  # a late frame is not followed
