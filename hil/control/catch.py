"""The catch region: the initial (theta, theta_dot) the closed loop recovers from, and the arming test on it.

The region is computed by simulation of the nonlinear rig on a grid (:mod:`hil.app.catch_region`) and kept
here as, per grid angle theta_k >= 0 [rad], the interval of rates [lo_k, hi_k] [rad/s] recovered from
(the cart at rest at the centre). The cart-pole is symmetric: (theta, theta_dot) is recovered exactly when
(-theta, -theta_dot) is. :meth:`CatchRegion.inside` answers for the region shrunk towards upright by
``margin`` (0.85: 85 % of the way out), and between two grid angles interpolates their intervals.
"""

from __future__ import annotations

import math
from dataclasses import dataclass


@dataclass(frozen=True)
class CatchRegion:
    """Recovered rate intervals per angle, and what the catches took.

    thetas: grid angles [rad], ascending from 0; lo, hi: recovered rates [rad/s] per angle (lo > hi:
    none); margin: the arming shrink factor (0..1]; peak_voltage [V], peak_current [A]: the largest
    command and armature current any recovered catch needed; v_limit [V], current_limit [A] (0: none):
    the driver's.
    """

    thetas: tuple[float, ...]
    lo: tuple[float, ...]
    hi: tuple[float, ...]
    margin: float = 0.85
    peak_voltage: float = 0.0
    peak_current: float = 0.0
    v_limit: float = math.inf
    current_limit: float = 0.0

    def recovered(self, theta: float, theta_dot: float) -> bool:
        """True when the unshrunk region holds (theta [rad], theta_dot [rad/s]); linear between grid angles."""
        if theta < 0:
            theta, theta_dot = -theta, -theta_dot
        th = self.thetas
        if theta > th[-1]:
            return False
        if theta == 0:  # its own mirror image: both rates must be held
            return abs(theta_dot) <= min(self.hi[0], -self.lo[0])
        k = next(i for i, v in enumerate(th) if v >= theta)
        if th[k] == theta or k == 0:
            return self.lo[k] <= theta_dot <= self.hi[k]
        if self.lo[k - 1] > self.hi[k - 1] or self.lo[k] > self.hi[k]:
            return False  # no interpolation towards an empty row
        f = (theta - th[k - 1]) / (th[k] - th[k - 1])
        lo = self.lo[k - 1] + f * (self.lo[k] - self.lo[k - 1])
        hi = self.hi[k - 1] + f * (self.hi[k] - self.hi[k - 1])
        return lo <= theta_dot <= hi

    def inside(self, theta: float, theta_dot: float) -> bool:
        """True when (theta, theta_dot) is inside the region shrunk by ``margin``: where the controller arms."""
        return self.recovered(theta / self.margin, theta_dot / self.margin)

    @property
    def max_angle(self) -> float:
        """The largest angle [rad] of the shrunk region (at any rate)."""
        out = [t for t, a, b in zip(self.thetas, self.lo, self.hi) if a <= b]
        return self.margin * max(out, default=0.0)

    @property
    def within_driver(self) -> list[str]:
        """What the recovered catches needed beyond the driver, in words (empty: nothing)."""
        out = []
        if self.peak_voltage > self.v_limit + 1e-9:
            out.append(f"the gain asks up to {self.peak_voltage:.1f} V > the driver's {self.v_limit:g} V "
                       f"(clamped: the region is what the clamp still recovers)")
        if self.current_limit > 0 and self.peak_current > self.current_limit + 1e-9:
            out.append(f"the motor draws up to {self.peak_current:.1f} A > the driver's {self.current_limit:g} A")
        if self.current_limit == 0:
            out.append(f"no current limit set (driver.current_limit = 0): the amplifier must supply "
                       f"{self.peak_current:.1f} A")
        return out


def region_report(c: CatchRegion) -> dict[str, object]:
    """The region as plain data (part of ``hil design --json``)."""
    return {"theta_rad": list(c.thetas), "theta_dot_lo_rad_s": list(c.lo), "theta_dot_hi_rad_s": list(c.hi),
            "margin": c.margin, "peak_voltage_v": c.peak_voltage, "peak_current_a": c.peak_current,
            "voltage_limit_v": c.v_limit, "current_limit_a": c.current_limit}


def region_from_report(rep: dict) -> CatchRegion:
    """Rebuild the region from :func:`region_report` output; ValueError when malformed."""
    try:
        thetas = tuple(float(v) for v in rep["theta_rad"])
        lo = tuple(float(v) for v in rep["theta_dot_lo_rad_s"])
        hi = tuple(float(v) for v in rep["theta_dot_hi_rad_s"])
        c = CatchRegion(thetas, lo, hi, float(rep["margin"]), float(rep["peak_voltage_v"]),
                        float(rep["peak_current_a"]), float(rep["voltage_limit_v"]), float(rep["current_limit_a"]))
    except (KeyError, TypeError, ValueError) as err:
        raise ValueError(f"catch region: {err}") from None
    if not thetas or len(lo) != len(thetas) or len(hi) != len(thetas) or list(thetas) != sorted(thetas) \
            or thetas[0] != 0 or not 0 < c.margin <= 1:
        raise ValueError("catch region: angles must ascend from 0 with one interval each, margin in (0, 1]")
    return c
