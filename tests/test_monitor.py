"""The stuck-encoder watch: frozen counts say *stuck* only when the filter disagrees or nothing moves at all."""

from __future__ import annotations

import math

from hil.control.monitor import InnovationMonitor

THETA_COUNT = 2 * math.pi / 4096  # rad per count
X_COUNT = 2e-5  # m per count


def monitor(block: int = 10) -> InnovationMonitor:
    """A watch of ``block`` samples on the counts above."""
    return InnovationMonitor(block=block, theta_count=THETA_COUNT, x_count=X_COUNT)


def feed(mon: InnovationMonitor, samples: list[tuple[float, float, float, float, float]]) -> list[bool]:
    """The verdict after each (z_theta, z_x, y_theta, y_x, nis)."""
    return [mon.add(*s) for s in samples]


def test_a_well_predicted_creeping_cart_is_not_stuck():
    """A slow loop at rest: pendulum count frozen, the cart count changing every sample, NIS almost constant.

    (What the 25 Hz VM rig did in CI, where a NIS-only rule called it stuck.)
    """
    cart_counts = [662, 634, 601, 555, 528, 491, 451, 419, 394, 380, 368, 362, 357, 350, 339, 326, 309, 290, 274, 259]
    samples = [(0.0, c * X_COUNT, 0.0, 1e-7 * (i % 2), 0.012) for i, c in enumerate(cart_counts)]
    mon = monitor()
    assert not any(feed(mon, samples))


def test_counts_frozen_while_the_prediction_moves_is_stuck():
    """Both counts frozen, the prediction drifting by several counts: the encoder does not show the motion."""
    samples = [(0.01, 0.02, -i * THETA_COUNT, 0.0, 2.0 + i) for i in range(10)]
    mon = monitor()
    verdicts = feed(mon, samples)
    assert verdicts == [False] * 9 + [True]
    assert "did not change in 10 samples" in mon.last_reason


def test_counts_and_innovations_frozen_is_stuck():
    """Both counts frozen and the NIS constant: filter and controller settled on a frozen reading."""
    samples = [(0.01, 0.02, 1e-4, 1e-6, 0.3)] * 10
    mon = monitor()
    assert feed(mon, samples)[-1]
    assert "innovations froze" in mon.last_reason


def test_a_live_encoder_with_noisy_innovations_is_not_stuck():
    """Counts that change and a NIS that wanders: working."""
    samples = [(i * THETA_COUNT, (i % 3) * X_COUNT, 1e-4 * (-1) ** i, 1e-6 * i, float(i % 4)) for i in range(40)]
    assert not any(feed(monitor(), samples))


def test_the_verdict_comes_per_block():
    """No verdict before a block is full; each block is judged on its own samples only."""
    frozen = [(0.01, 0.02, 1e-4, 1e-6, 0.3)] * 9
    mon = monitor()
    assert not any(feed(mon, frozen))
    assert not mon.add(0.011, 0.02, 1e-4, 1e-6, 0.3)  # one count changed in this block: not stuck
    assert feed(mon, [(0.011, 0.02, 1e-4, 1e-6, 0.3)] * 10)[-1]  # the next block froze
