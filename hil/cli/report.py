"""Printing a run's summary (``hil sim``, ``hil run``): JSON (valid: NaN as null, :func:`dumps_json`), or text
with the same key names, a line per field the README's table lists, "-" where there are no data."""

from __future__ import annotations

import math
from typing import Any

from hil.cli.args import dumps_json

__all__ = ["SUMMARY_KEYS", "dumps_json", "format_value", "print_summary", "summary_lines"]

SUMMARY_KEYS = (
    "outcome",
    "balanced",
    "final_mode",
    "reason",
    "interrupted_by",
    "settle_time_s",
    "max_abs_theta_rad",
    "max_abs_x_m",
    "final_theta_rad",
    "final_x_m",
    "max_abs_voltage_v",
    "voltage_limit_v",
    "end_stop_impacts",
    "faults",
    "recoveries",
    "cycles",
    "deadline_misses",
    "skipped_cycles",
    "host_stalls",
    "frames",
    "bus_state",
    "last_bus_error",
    "compute_us",
    "sample_age_us",
    "estimate_rms_error",
    "sim_seconds",
    "wall_seconds",
    "realtime_factor",
)


def format_value(v: Any) -> str:
    """One summary value as text: numbers to 6 significant digits, "-" for no data (None, NaN), nested
    tables as ``key value`` pairs (``{...}`` around inner tables), lists of faults as ``t_s: reason``."""
    if v is None or (isinstance(v, float) and not math.isfinite(v)):
        return "-"
    if isinstance(v, bool):
        return str(v)
    if isinstance(v, float):
        return f"{v:.6g}"
    if isinstance(v, dict):
        if not v:
            return "-"
        return "  ".join(
            f"{k} {'{' + format_value(x) + '}' if isinstance(x, dict) and x else format_value(x)}" for k, x in v.items()
        )
    if isinstance(v, list):
        if not v:
            return "-"
        return "; ".join(
            f"{format_value(f.get('t_s'))} s: {f.get('reason')}" if isinstance(f, dict) else format_value(f) for f in v
        )
    return str(v) if v != "" else "-"


def summary_lines(summary: dict[str, Any]) -> list[str]:
    """The text summary: a line per field of :data:`SUMMARY_KEYS` the summary has."""
    return [f"{k:22s} {format_value(summary[k])}" for k in SUMMARY_KEYS if k in summary]


def print_summary(summary: dict[str, Any], as_json: bool) -> None:
    """The summary as JSON, or as :func:`summary_lines`."""
    if as_json:
        print(dumps_json(summary))
        return
    print("\n".join(summary_lines(summary)))


def print_swing_up(summary: dict[str, Any]) -> None:
    """The swing-up's phases as text lines (nothing without --swing-up)."""
    su = summary.get("swing_up")
    if not su:
        return

    def at(v: float | None) -> str:
        return "never" if v is None else f"{v:.3f} s"

    print(f"{'swing_up_start':22s} {at(su['start_s'])}")
    for i, a in enumerate(su["attempts"], 1):
        print(f"{'catch ' + str(i):22s} {a['t_s']:.3f} s  {a['outcome']}")
    print(f"{'balance_start':22s} {at(su['balance_start_s'])}")
    print(f"{'swing_up_time':22s} {at(su['swing_up_time_s'])}")
    print(f"{'swing_up_peak_abs_x':22s} {su['peak_abs_x_m']:.3f} m")
    print(f"{'swing_up_misses':22s} {su['misses']} (passes over the top not caught)")
