"""Angles: the pendulum's angle wrapped to the nearest upright."""

from __future__ import annotations

import math


def wrap_angle(theta: float) -> float:
    """theta [rad] wrapped into [-pi, pi)."""
    return theta - 2.0 * math.pi * math.floor((theta + math.pi) / (2.0 * math.pi))
