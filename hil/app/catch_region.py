"""The catch region by simulation: the design's loop on the rig's nonlinear plant, from a grid of starts.

Each start (theta0, theta_dot0) with the cart at rest at the centre runs ``horizon`` seconds of the
firmware simulator's plant (the project's full nonlinear cart-pole with motor, amplifier current limit,
friction and end stops) under the discrete loop from the moment the controller arms: the design's gain on
the true state (the Kalman filter's error is left to the margin), clamped to the driver's voltage limit,
held for one period. A start is recovered when |theta| stays below ``limits.theta_max``, |x| below
``limits.x_max``, and it ends upright within the settle band. The voltage the gain asked for and the
armature current the motor would draw without a current limit, (V - Ke x_dot) / R, are kept as the catch's
needs, to say whether the driver can supply them.
"""

from __future__ import annotations

import math
from dataclasses import replace

import numpy as np

from firmware_sim.plant import Plant, back_emf
from hil.app.outcome import SETTLE_BAND
from hil.control.catch import CatchRegion
from hil.control.design import Design
from hil.params import RigParams

THETAS = tuple(round(0.05 * k, 2) for k in range(10))  # 0 .. 0.45 rad
RATES = tuple(round(-3.0 + 0.5 * k, 1) for k in range(13))  # -3 .. 3 rad/s
HORIZON_S = 2.0
MARGIN = 0.85  # the controller arms inside 85 % of the region (the estimate's error, the grid between rows)


def catch(p: RigParams, d: Design, theta0: float, theta_dot0: float, *,
          horizon: float = HORIZON_S) -> tuple[bool, float, float]:
    """One catch: (recovered, peak |V| asked [V], peak |i| needed [A])."""
    plant = Plant(p, theta0=theta0, max_step=d.dt)
    plant.s.theta_dot = theta_dot0
    k = np.asarray(d.K_d, dtype=float).ravel()
    lim, v_lim, ke, R = p.limits, p.driver.v_limit, back_emf(p.drive, 1.0), p.drive.R
    peak_v = peak_i = 0.0
    for _ in range(round(horizon / d.dt)):
        s = plant.s
        if abs(s.theta) > lim.theta_max or abs(s.x) > lim.x_max:
            return False, peak_v, peak_i
        if abs(s.theta) < SETTLE_BAND / 5 and abs(s.theta_dot) < 0.01 and abs(s.x_dot) < 0.01:
            return True, peak_v, peak_i  # settled: upright and the cart all but stopped
        u = -float(k @ np.array(s.mech))
        peak_v = max(peak_v, abs(u))
        u = max(-v_lim, min(v_lim, u))
        peak_i = max(peak_i, abs((u - ke * s.x_dot) / R))
        plant.advance(d.dt, u)
    return abs(math.remainder(plant.s.theta, 2 * math.pi)) < SETTLE_BAND, peak_v, peak_i


def catch_region(p: RigParams, d: Design, *, thetas: tuple[float, ...] = THETAS, rates: tuple[float, ...] = RATES,
                 margin: float = MARGIN, horizon: float = HORIZON_S, refine: int = 4) -> CatchRegion:
    """The region: per grid angle, the contiguous interval of recovered rates around the middle of those
    recovered on the rate grid, its ends refined by ``refine`` bisections between a recovered rate and a miss."""
    lo, hi, peak = [], [], [0.0, 0.0]

    def ok(th: float, w: float) -> bool:
        rec, v, i = catch(p, d, th, w, horizon=horizon)
        if rec:
            peak[0], peak[1] = max(peak[0], v), max(peak[1], i)
        return rec

    def edge(th: float, good: float, bad: float) -> float:
        for _ in range(refine):
            mid = 0.5 * (good + bad)
            good, bad = (mid, bad) if ok(th, mid) else (good, mid)
        return good

    for th in thetas:
        rec = [ok(th, w) for w in rates]
        idx = [j for j, r in enumerate(rec) if r]
        if not idx:
            lo.append(math.inf)
            hi.append(-math.inf)
            continue
        a = b = idx[len(idx) // 2]
        while a > 0 and rec[a - 1]:
            a -= 1
        while b < len(rates) - 1 and rec[b + 1]:
            b += 1
        lo.append(edge(th, rates[a], rates[a - 1]) if a > 0 else rates[a])
        hi.append(edge(th, rates[b], rates[b + 1]) if b < len(rates) - 1 else rates[b])
    return CatchRegion(tuple(thetas), tuple(lo), tuple(hi), margin, peak[0], peak[1], p.driver.v_limit,
                       p.driver.current_limit)


def with_catch_region(p: RigParams, d: Design, **kw: object) -> Design:
    """``d`` with its catch region computed for rig ``p``."""
    return replace(d, catch=catch_region(p, d, **kw))
