"""Plausibility of encoder samples and a watch on the Kalman innovations.

:class:`SampleGate` rejects a sample whose jump from the last accepted one is beyond what the physics
allows in the time between them (a glitch, a corrupted frame whose CRC happened to hold). A rejected
sample is treated as lost: the filter predicts only.

:class:`InnovationMonitor` watches the counts, the innovations and the drive force of every sample while
balancing. A stuck encoder freezes the measurement while the filter keeps predicting and the controller
keeps pushing: the innovation drifts with counts that never change, or the controller pushes the cart
harder than any dry friction could hold it and neither count moves. Dry friction really holds a cart
still (and pivot friction a pendulum) while the model predicts small motion, so "nothing moves" alone
is no evidence on a real rig: a frozen encoder on a rig at rest cannot be told from the rig at rest
until the command would have moved the cart (docs/friction.md).
"""

from __future__ import annotations

import math
from dataclasses import dataclass

_remainder = math.remainder
_TWO_PI = 2 * math.pi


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
            d_theta = abs(_remainder(theta - th0, _TWO_PI))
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
    """Finds a stuck encoder from frozen counts, the innovations and the drive force, sample by sample.

    Fed, while balancing, each sample's measurement, its innovation against the prediction (before the
    update, accepted or not), its NIS and the drive force [N] the command put on the cart. Since the counts
    last changed on either axis (the *frozen span*), it says *stuck* when the span is at least
    ``min_frozen`` samples long and

    - the innovation moved by more than ``moving_counts`` counts, and by more than ``moving_sigmas`` times
      its own standard deviation, on either axis: the filter predicts a motion the encoder does not show (in
      a slow loop one period's prediction spreads over many counts: at 25 Hz the cart's innovation has a
      standard deviation of about 14 counts, and a range of 4 counts over two samples is noise); or
    - the drive force stayed above ``hold_force`` [N] for the last ``min_frozen`` samples: no dry friction
      holds a cart against that, so a live encoder would have shown it move; or
    - with ``fixed_point`` (a design that assumes no friction) the NIS did not vary over a block of ``block``
      samples of the span (standard deviation below ``min_std``): filter and controller have settled on a
      frozen reading, which a frictionless upright pendulum never does.

    All need counts frozen on both axes: a well-predicted motion also gives a near-constant NIS (a slow loop
    with a long pendulum at rest and a cart creeping back to the centre, counts changing every sample).
    """

    block: int
    theta_count: float
    x_count: float
    moving_counts: float = 3.0
    moving_sigmas: float = 6.0
    min_std: float = 0.05
    hold_force: float = math.inf
    min_frozen: int = 20
    fixed_point: bool = True
    n: int = 0
    last_reason: str = ""

    def __post_init__(self) -> None:
        self.z_last: tuple[float, float] | None = None
        self.reset()

    def reset(self) -> None:
        """Start a new frozen span (forget the last counts too)."""
        self.z_last = None
        self._new_span()

    def _new_span(self) -> None:
        self.n, self.pushed, self.total, self.total_sq = 0, 0, 0.0, 0.0
        self.y_lo = [math.inf, math.inf]
        self.y_hi = [-math.inf, -math.inf]

    def add(self, z_theta: float, z_x: float, y_theta: float, y_x: float, nis: float,
            force: float = 0.0, sigma: tuple[float, float] = (0.0, 0.0)) -> bool:
        """Take one sample; True when the frozen span says the encoder is stuck (``last_reason`` says why).

        ``sigma``: the standard deviations [rad, m] of the theta and x innovations (the filter's S).
        """
        z = (z_theta, z_x)
        if self.z_last != z:
            self.z_last = z
            if self.min_frozen > 1 and y_theta == y_theta and y_x == y_x:  # not NaN
                # the usual case of a moving rig: a new span of one sample, nothing to judge yet (what
                # _new_span and the steps below give, written out)
                self.n, self.total, self.total_sq = 1, nis, nis * nis
                self.pushed = 1 if abs(force) > self.hold_force else 0
                self.y_lo = [y_theta, y_x]
                self.y_hi = [y_theta, y_x]
                return False
            self._new_span()
        self.n += 1
        self.total += nis
        self.total_sq += nis * nis
        self.pushed = self.pushed + 1 if abs(force) > self.hold_force else 0
        lo, hi = self.y_lo, self.y_hi
        lo[0], lo[1] = min(lo[0], y_theta), min(lo[1], y_x)
        hi[0], hi[1] = max(hi[0], y_theta), max(hi[1], y_x)
        n = self.n
        if n < self.min_frozen:
            return False
        k = self.moving_sigmas
        spread_theta, spread_x = self.y_hi[0] - self.y_lo[0], self.y_hi[1] - self.y_lo[1]
        moved = max(spread_theta / self.theta_count if spread_theta > k * sigma[0] else 0.0,
                    spread_x / self.x_count if spread_x > k * sigma[1] else 0.0)
        if moved > self.moving_counts:
            self.last_reason = f"the counts did not change in {n} samples while the prediction moved {moved:.0f} counts"
            return True
        if self.pushed >= self.min_frozen:
            self.last_reason = (f"the counts did not change in {n} samples while the cart was pushed with more than "
                                f"{self.hold_force:.2g} N (the most dry friction is trusted to hold)")
            return True
        if self.fixed_point and n % self.block == 0:  # the NIS of each block of the span, on its own
            mean = self.total / self.block
            std = math.sqrt(max(0.0, self.total_sq / self.block - mean * mean))
            self.total = self.total_sq = 0.0
            if std < self.min_std:
                self.last_reason = f"the counts and the innovations froze (NIS std {std:.3g} over {self.block} samples)"
                return True
        return False
