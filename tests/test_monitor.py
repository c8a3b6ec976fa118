"""The stuck-encoder watch: frozen counts say *stuck* only when the filter disagrees, the cart was pushed harder
than friction holds, or (on a frictionless design) nothing moves at all."""

from __future__ import annotations

import math

from hil.control.monitor import InnovationMonitor

THETA_COUNT = 2 * math.pi / 4096  # rad per count
X_COUNT = 2e-5  # m per count
HOLD_N = 2.0  # the force friction is trusted to hold [N]


def monitor(block: int = 10, *, fixed_point: bool = True, min_frozen: int = 5) -> InnovationMonitor:
    """A watch of ``block`` samples on the counts above."""
    return InnovationMonitor(block=block, theta_count=THETA_COUNT, x_count=X_COUNT, hold_force=HOLD_N,
                             min_frozen=min_frozen, fixed_point=fixed_point)


def feed(mon: InnovationMonitor, samples: list[tuple[float, ...]]) -> list[bool]:
    """The verdict after each (z_theta, z_x, y_theta, y_x, nis[, force])."""
    return [mon.add(*s) for s in samples]


def test_a_well_predicted_creeping_cart_is_not_stuck():
    """A slow loop at rest: pendulum count frozen, the cart count changing every sample, NIS almost constant.

    (What the 25 Hz VM rig did in CI, where a NIS-only rule called it stuck.)
    """
    cart_counts = [662, 634, 601, 555, 528, 491, 451, 419, 394, 380, 368, 362, 357, 350, 339, 326, 309, 290, 274, 259]
    samples = [(0.0, c * X_COUNT, 0.0, 1e-7 * (i % 2), 0.012) for i, c in enumerate(cart_counts)]
    assert not any(feed(monitor(), samples))


def test_counts_frozen_while_the_prediction_moves_is_stuck():
    """Both counts frozen, the prediction drifting by a count a sample: stuck once it moved over 3 counts."""
    samples = [(0.01, 0.02, -i * THETA_COUNT, 0.0, 2.0 + i) for i in range(10)]
    mon = monitor()
    assert feed(mon, samples[:5]) == [False] * 4 + [True]  # the fifth: 4 counts moved, and min_frozen reached
    assert "did not change in 5 samples" in mon.last_reason


def test_a_cart_pushed_beyond_what_friction_holds_that_shows_no_count_is_stuck():
    samples = [(0.01, 0.02, 1e-5 * (-1) ** i, 1e-7 * (-1) ** i, float(i % 3), 3.0 * HOLD_N) for i in range(12)]
    mon = monitor(fixed_point=False)
    assert feed(mon, samples[:5]) == [False] * 4 + [True]
    assert "pushed with more than 2 N" in mon.last_reason


def test_a_cart_held_by_friction_is_not_stuck_however_long_it_rests():
    """Frozen counts, steady innovations, a push below the hold force: a rig at rest on a design with friction."""
    samples = [(0.01, 0.02, 1e-4, 1e-6, 0.3, 0.9 * HOLD_N)] * 1000
    assert not any(feed(monitor(fixed_point=False), samples))


def test_a_push_must_last_min_frozen_samples_in_a_row():
    pulses = [(0.01, 0.02, 1e-5, 1e-7, 0.3, (3.0 if i % 4 == 0 else 0.5) * HOLD_N) for i in range(100)]
    assert not any(feed(monitor(fixed_point=False), pulses))


def test_counts_and_innovations_frozen_is_stuck_on_a_frictionless_design():
    """Both counts frozen and the NIS constant: filter and controller settled on a frozen reading."""
    samples = [(0.01, 0.02, 1e-4, 1e-6, 0.3)] * 10
    mon = monitor()
    assert feed(mon, samples) == [False] * 9 + [True]
    assert "innovations froze" in mon.last_reason


def test_a_live_encoder_with_noisy_innovations_is_not_stuck():
    """Counts that change and a NIS that wanders: working."""
    samples = [(i * THETA_COUNT, (i % 3) * X_COUNT, 1e-4 * (-1) ** i, 1e-6 * i, float(i % 4), 5.0) for i in range(40)]
    assert not any(feed(monitor(), samples))


def test_a_count_change_starts_a_new_frozen_span():
    frozen = [(0.01, 0.02, 1e-4, 1e-6, 0.3)] * 9
    mon = monitor()
    assert not any(feed(mon, frozen))
    assert not mon.add(0.011, 0.02, 1e-4, 1e-6, 0.3)  # one count changed: the span starts again
    assert feed(mon, [(0.011, 0.02, 1e-4, 1e-6, 0.3)] * 9) == [False] * 8 + [True]


def test_a_spread_within_the_innovations_own_noise_is_not_stuck():
    """A slow loop: the cart's innovation has a standard deviation of 14 counts, so a range of 4 counts while
    the counts hold is noise; the same range against a filter that expects 0.3 counts is a frozen encoder."""
    samples = [(0.01, 0.02, 0.0, (i % 2) * 4 * X_COUNT, 1.0) for i in range(6)]
    slow = monitor(min_frozen=2)
    assert not any(slow.add(*s, 0.0, (THETA_COUNT, 14 * X_COUNT)) for s in samples)
    fast = monitor(min_frozen=2)
    assert [fast.add(*s, 0.0, (THETA_COUNT, 0.3 * X_COUNT)) for s in samples][1]
    assert "moved 4 counts" in fast.last_reason
