"""Plausibility of encoder samples and a watch on the Kalman innovations.

:class:`SampleGate` rejects a sample whose jump from the last accepted one is beyond what the physics
allows in the time between them (a glitch, a corrupted frame whose CRC happened to hold). A rejected
sample is treated as lost: the filter predicts only.

:class:`InnovationMonitor` watches the innovations of every sample while balancing. With a working
encoder they are quantisation noise and unmodelled motion: the NIS wanders (mean ~2, standard deviation
~2 for two measurements) and the counts change every few milliseconds. A stuck encoder freezes the
measurement while the filter keeps predicting: the innovation drifts with counts that never change, or
filter and controller settle on a fixed point where the innovation is constant.
"""

from __future__ import annotations

import math
from dataclasses import dataclass


@dataclass
class SampleGate:
    """Rejects implausible jumps: |d theta| > max_theta_rate dt + theta_margin (likewise x)."""

    max_theta_rate: float
    max_x_rate: float
    theta_margin: float
    x_margin: float
    last: tuple[float, float, float] | None = None  # (time, theta, x) of the last accepted sample
    rejected: int = 0

    def accept(self, t: float, theta: float, x: float) -> bool:
        """True (and remembered) when the sample at time t [s] is physically plausible."""
        if self.last is not None:
            t0, th0, x0 = self.last
            dt = max(0.0, t - t0)
            d_theta = abs(math.remainder(theta - th0, 2 * math.pi))
            if d_theta > self.max_theta_rate * dt + self.theta_margin or \
                    abs(x - x0) > self.max_x_rate * dt + self.x_margin:
                self.rejected += 1
                return False
        self.last = (t, theta, x)
        return True

    def reset(self) -> None:
        """Forget the last sample (after a restart)."""
        self.last = None


@dataclass
class InnovationMonitor:
    """Finds a stuck encoder from the innovations of every sample, block by block.

    Fed, while balancing, each sample's measurement and its innovation against the prediction (before the
    update, accepted or not). A block of ``block`` samples says *stuck* when either

    - the measurement did not change by a single count on either axis while the innovation moved by more
      than ``moving_counts`` counts: the filter predicts motion the encoder does not show; or
    - the measurement did not change by a single count on either axis and the NIS did not vary either
      (standard deviation below ``min_std``): filter and controller have settled on a frozen reading.

    Both need counts frozen on both axes: a well-predicted motion also gives a near-constant NIS (a slow loop
    with a long pendulum at rest and a cart creeping back to the centre, counts changing every sample). A
    working encoder on a balancing pendulum changes its counts every few milliseconds, and when it does
    not, the prediction does not move by more than a count or so either.
    """

    block: int
    theta_count: float
    x_count: float
    moving_counts: float = 2.0
    min_std: float = 0.05
    n: int = 0
    last_reason: str = ""

    def __post_init__(self) -> None:
        self.reset()

    def reset(self) -> None:
        """Start a new block."""
        self.n, self.total, self.total_sq = 0, 0.0, 0.0
        self.z_lo = [math.inf, math.inf]
        self.z_hi = [-math.inf, -math.inf]
        self.y_lo = [math.inf, math.inf]
        self.y_hi = [-math.inf, -math.inf]

    def add(self, z_theta: float, z_x: float, y_theta: float, y_x: float, nis: float) -> bool:
        """Take one sample; True when a full block says the encoder is stuck (``last_reason`` says why)."""
        self.n += 1
        self.total += nis
        self.total_sq += nis * nis
        for i, (z, y) in enumerate(((z_theta, y_theta), (z_x, y_x))):
            self.z_lo[i] = min(self.z_lo[i], z)
            self.z_hi[i] = max(self.z_hi[i], z)
            self.y_lo[i] = min(self.y_lo[i], y)
            self.y_hi[i] = max(self.y_hi[i], y)
        if self.n < self.block:
            return False
        mean = self.total / self.n
        std = math.sqrt(max(0.0, self.total_sq / self.n - mean * mean))
        frozen = all(self.z_hi[i] == self.z_lo[i] for i in (0, 1))
        moved = max((self.y_hi[0] - self.y_lo[0]) / self.theta_count, (self.y_hi[1] - self.y_lo[1]) / self.x_count)
        n = self.n
        self.reset()
        if frozen and moved > self.moving_counts:
            self.last_reason = (f"the counts did not change in {n} samples while the prediction moved "
                                f"{moved:.0f} counts")
            return True
        if frozen and std < self.min_std:
            self.last_reason = f"the counts and the innovations froze (NIS std {std:.3g} over {n} samples)"
            return True
        return False
