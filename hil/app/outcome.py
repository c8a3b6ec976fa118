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
from hil.node.telemetry import RunStats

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


STOP_SIGNALS = ("SIGINT", "SIGTERM")


def end_reason(stop: bool | str) -> str:
    """The reason of a stop at the end of a run: the signal's name when ``stop`` is one (what a
    ``should_stop()`` returned), else "end of run"."""
    return stop if isinstance(stop, str) and stop else "end of run"


def describe_end(summary: dict[str, Any], ctl: Controller, stats: RunStats, *, bus: str = "") -> str:
    """How a run ended, in words: interrupted (by which signal), no frames from the rig (on ``bus``), which
    fault, never caught and why, not settled, or balanced."""
    parts = []
    if ctl.reason in STOP_SIGNALS:
        parts.append(f"interrupted by {ctl.reason} after {_span(stats):.3g} s")
    if stats.rows_with_sample == 0:
        where = f" on {bus}" if bus else ""
        parts.append(f"no frames from the rig: no EncoderSample{where} in {_span(stats):.3g} s")
        return "; ".join(parts)
    sup = ctl.sup
    if summary["balanced"]:
        settle = summary.get("settle_time_s")
        parts.append("balanced" + (f", settled after {settle:.3g} s" if settle is not None else ""))
    elif summary["final_mode"] == "fault":
        parts.append(f"safe stop: {summary['reason']}")
    elif ctl.balance_start is None and not ctl.faults:
        if stats.min_abs_theta_meas >= sup.catch_angle:
            why = (f"|theta| never came inside the catch angle ({stats.min_abs_theta_meas:.3g} rad at the "
                   f"closest, catch below {sup.catch_angle:g} rad)")
        elif stats.min_abs_x_meas >= sup.x_max:
            why = f"the cart never came inside the cart limit ({stats.min_abs_x_meas:.3g} m, limit {sup.x_max:g} m)"
        else:
            why = f"never inside the catch angle for the {sup.catch_dwell * 1e3:g} ms a catch needs"
        parts.append(f"never caught: {why}")
    else:
        parts.append(why_not_balanced(summary, caught=ctl.balance_start is not None or ctl.recoveries > 0))
    return "; ".join(parts)


def _span(stats: RunStats) -> float:
    return stats.t_last - stats.t_first if stats.rows else 0.0


def controller_outcome(ctl: Controller, t0: float) -> dict[str, Any]:
    """The summary fields of how the controller ended: mode, reason, every fault (time from ``t0`` [s])."""
    return {
        "final_mode": ctl.mode.name.lower(),
        "reason": ctl.reason,
        "faults": [{"t_s": t - t0, "reason": why} for t, why in ctl.faults],
        "recoveries": ctl.recoveries,
    }


def swing_summary(ctl: Controller, t0: float) -> dict[str, Any]:
    """The swing-up's phases, times from ``t0`` [s]: every swing-up start, each catch attempt (time and
    outcome: balancing, fell), the balance start, the swing-up time (first start to the last balance start),
    the peak |x| [m] while swinging and the passes over the top that were not caught (``misses``)."""
    start = ctl.swing_start
    bal = ctl.balance_start if ctl.balance_start is not None and ctl.attempts else None
    return {"start_s": start - t0 if start is not None else None,
            "starts_s": [s - t0 for s in ctl.swing_starts],
            "attempts": [{"t_s": a[0] - t0, "outcome": a[1]} for a in ctl.attempts],
            "balance_start_s": bal - t0 if bal is not None else None,
            "swing_up_time_s": bal - start if bal is not None and start is not None else None,
            "peak_abs_x_m": ctl.swing_peak_x,
            "misses": ctl.swing_misses}
