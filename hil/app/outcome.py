"""How a run ended: the one rule for "balanced", the settle time, and the parts every summary shares.

``hil sim``, ``hil run``, ``hil faults`` and the robustness sweep all judge a run here. A run is
*balanced* when the controller caught the pendulum, was never left in a fault, ended cleanly, the angle at
the end is inside the settle band, and the cart never hit an end stop. Where ``hil run`` really differs
(it has no truth, so the estimate stands in for the angle and the end stops are unknown; a stop by a
signal counts as a clean end) it passes that as a parameter.
"""

from __future__ import annotations

import math
from collections.abc import Sequence
from typing import Any

import numpy as np

from hil.control.controller import Controller, Mode

SETTLE_BAND = math.radians(0.5)  # |theta| inside this [rad] counts as settled
CLEAN_ENDS = ("", "end of run")  # reasons a run may stop for and still count as balanced
INTERRUPTED_ENDS = (*CLEAN_ENDS, "SIGINT", "SIGTERM")  # hil run: a stop by a signal is a clean end too


def is_balanced(ctl: Controller, final_theta: float, *, end_stop_impacts: int = 0,
                clean_ends: Sequence[str] = CLEAN_ENDS) -> bool:
    """The rule: caught, not left in a fault, a clean end, |theta| [rad] at the end < :data:`SETTLE_BAND`,
    no end-stop impact."""
    return bool(ctl.mode in (Mode.BALANCING, Mode.STOPPED) and ctl.reason in clean_ends
                and (ctl.recoveries > 0 or not ctl.faults) and ctl.balance_start is not None
                and abs(final_theta) < SETTLE_BAND and end_stop_impacts == 0)


def why_not_balanced(summary: dict[str, Any], *, caught: bool) -> str:
    """Why a run (its summary; ``caught``: balancing ever started) does not count as balanced, in words."""
    if summary["final_mode"] == "fault":
        return f"safe stop: {summary['reason']}"
    if summary.get("end_stop_impacts"):
        return f"{summary['end_stop_impacts']} end-stop impacts"
    if not caught:
        return "never caught"
    return (f"not settled: |theta| = {math.degrees(abs(summary['final_theta_rad'])):.2f} deg > "
            f"{math.degrees(SETTLE_BAND):g} deg at the end")


def settle_time(t: np.ndarray, theta: np.ndarray, band: float = SETTLE_BAND) -> float | None:
    """First time [s] after which |theta| stays within ``band`` [rad] to the end; None if never."""
    if t.size == 0:
        return None
    outside = np.nonzero(np.abs(theta) >= band)[0]
    if outside.size == 0:
        return float(t[0])
    last = outside[-1]
    if last + 1 >= t.size:
        return None
    return float(t[last + 1])


def controller_outcome(ctl: Controller, t0: float) -> dict[str, Any]:
    """The summary fields of how the controller ended: mode, reason, every fault (time from ``t0`` [s])."""
    return {
        "final_mode": ctl.mode.name.lower(),
        "reason": ctl.reason,
        "faults": [{"t_s": t - t0, "reason": why} for t, why in ctl.faults],
        "recoveries": ctl.recoveries,
    }
