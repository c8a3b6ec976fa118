"""Plausibility of encoder samples and a watch on the Kalman innovations.

:class:`SampleGate` rejects a sample whose jump from the last accepted one is beyond what the physics
allows in the time between them (a glitch, a corrupted frame whose CRC happened to hold). A rejected
sample is treated as lost: the filter predicts only.

:class:`InnovationMonitor` watches the normalised innovation squared (NIS) of each measurement update
while balancing. With a working encoder the innovations are quantisation noise and unmodelled motion:
the NIS wanders (mean ~2, standard deviation ~2 for two measurements). A stuck encoder freezes the
measurement while the filter keeps predicting, and the closed loop of filter and controller settles to a
fixed point where the innovation is constant: the NIS stops moving. A block whose NIS standard deviation
falls below ``min_std`` flags it.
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
    """Flags frozen innovations: NIS standard deviation below ``min_std`` over a block of ``block`` updates."""

    block: int
    min_std: float = 0.05
    n: int = 0
    total: float = 0.0
    total_sq: float = 0.0
    last_std: float = math.nan
    last_mean: float = math.nan

    def add(self, nis: float) -> bool:
        """Take one update's NIS; True when a full block says the innovations froze."""
        self.n += 1
        self.total += nis
        self.total_sq += nis * nis
        if self.n < self.block:
            return False
        mean = self.total / self.n
        self.last_mean = mean
        self.last_std = math.sqrt(max(0.0, self.total_sq / self.n - mean * mean))
        self.n, self.total, self.total_sq = 0, 0.0, 0.0
        return self.last_std < self.min_std

    def reset(self) -> None:
        """Start a new block."""
        self.n, self.total, self.total_sq = 0, 0.0, 0.0
