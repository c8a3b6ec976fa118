"""Printing a run's summary (``hil sim``, ``hil run``): JSON (valid: NaN as null, :func:`dumps_json`), or the
fields people read first."""

from __future__ import annotations

from typing import Any

from hil.cli.args import dumps_json

__all__ = ["SUMMARY_KEYS", "dumps_json", "print_summary"]

SUMMARY_KEYS = ("balanced", "final_mode", "reason", "settle_time_s", "max_abs_theta_rad", "max_abs_x_m",
                "final_theta_rad", "final_x_m", "max_abs_voltage_v", "cycles", "deadline_misses", "sim_seconds",
                "wall_seconds", "realtime_factor")


def print_summary(summary: dict[str, Any], as_json: bool) -> None:
    """The summary as JSON, or a line per field of :data:`SUMMARY_KEYS` present, compute times and errors."""
    if as_json:
        print(dumps_json(summary))
        return
    for k in SUMMARY_KEYS:
        if k in summary:
            v = summary[k]
            print(f"{k:22s} {v:.6g}" if isinstance(v, float) else f"{k:22s} {v}")
    c = summary.get("compute_us")
    if c:
        print(f"{'compute_us':22s} p50 {c['p50']:.1f}  p99 {c['p99']:.1f}  max {c['max']:.1f}")
    if summary.get("estimate_rms_error"):
        errs = "  ".join(f"{k} {v:.3g}" for k, v in summary["estimate_rms_error"].items())
        print(f"{'estimate_rms_error':22s} {errs}")
