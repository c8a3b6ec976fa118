"""What a sweep found: success rate and settle times per value of each swept axis, and a plot.

The table groups the rows by the value of each axis in turn (all other axes pooled): runs, balanced
(count and share), failed runs (errors), the settle time's median and 90th percentile, and the median
peak cart excursion. Success is the ``balanced`` column of the ``sim`` kind.
"""

from __future__ import annotations

import json
import math
from collections import defaultdict
from collections.abc import Sequence
from typing import Any

import numpy as np


def _key(v: Any) -> Any:
    return json.dumps(v, sort_keys=True) if isinstance(v, (list, dict)) else v


def _stats(rows: Sequence[dict[str, Any]]) -> dict[str, Any]:
    ok = [r for r in rows if not r.get("error")]
    bal = [r for r in ok if r.get("balanced") is True]
    settle = np.array([r["settle_time_s"] for r in bal if isinstance(r.get("settle_time_s"), (int, float))])
    xs = np.array([r["max_abs_x_m"] for r in ok if isinstance(r.get("max_abs_x_m"), (int, float))])
    return {
        "runs": len(rows),
        "failed": len(rows) - len(ok),
        "balanced": len(bal),
        "balanced_share": len(bal) / len(ok) if ok else None,
        "settle_median_s": float(np.median(settle)) if settle.size else None,
        "settle_p90_s": float(np.percentile(settle, 90)) if settle.size else None,
        "max_abs_x_median_m": float(np.median(xs)) if xs.size else None,
    }


def by_axis(rows: Sequence[dict[str, Any]], axes: Sequence[str]) -> dict[str, list[dict[str, Any]]]:
    """For each axis, one entry per distinct value (sorted where the values are numbers)."""
    out: dict[str, list[dict[str, Any]]] = {}
    for axis in axes:
        groups: dict[Any, list[dict[str, Any]]] = defaultdict(list)
        values: dict[Any, Any] = {}
        for r in rows:
            k = _key(r.get(axis))
            groups[k].append(r)
            values[k] = r.get(axis)
        keys = list(groups)
        if all(isinstance(values[k], (int, float)) and not isinstance(values[k], bool) for k in keys):
            keys.sort(key=lambda k: values[k])
        out[axis] = [{"value": values[k], **_stats(groups[k])} for k in keys]
    return out


def summarize(rows: Sequence[dict[str, Any]], axes: Sequence[str], binned_axes: Sequence[str] = ()) -> dict[str, Any]:
    """All rows pooled, and per axis value; ``binned_axes`` (random draws) and axes with more than 12
    distinct values in 6 equal bins."""
    to_bin = [a for a in axes if a in binned_axes or _distinct(rows, a) > 12]
    table = by_axis(rows, [a for a in axes if a not in to_bin])
    binned = {a: _binned(rows, a) for a in to_bin}
    worst = [{"run": r["run"], **{a: r.get(a) for a in axes}, "outcome": r.get("error") or r.get("outcome")}
             for r in rows if r.get("error") or r.get("balanced") is not True]
    out = {"all": _stats(rows), "by_axis": table, "binned": binned, "not_balanced": worst}
    for column, module in ROW_REPORTS.items():  # a kind whose rows carry figures of their own
        if any(column in r for r in rows):
            import importlib

            out["kind_report"] = {"module": module, **importlib.import_module(module).summarize(list(rows))}
    return out


# a column that marks a kind's rows -> the module whose summarize(rows) and markdown(summary) report them
ROW_REPORTS = {"within_tolerance": "hil.suites.identify_recovery"}


def _distinct(rows: Sequence[dict[str, Any]], axis: str) -> int:
    return len({_key(r.get(axis)) for r in rows})


def _binned(rows: Sequence[dict[str, Any]], axis: str, bins: int = 6) -> list[dict[str, Any]]:
    vals = [r.get(axis) for r in rows]
    if not all(isinstance(v, (int, float)) and not isinstance(v, bool) for v in vals):
        return []
    lo, hi = min(vals), max(vals)
    edges = np.linspace(lo, hi, bins + 1)
    out = []
    for i in range(bins):
        inside = [r for r, v in zip(rows, vals) if edges[i] <= v < edges[i + 1] or (i == bins - 1 and v == hi)]
        out.append({"value": [float(edges[i]), float(edges[i + 1])], **_stats(inside)})
    return out


def _fmt(v: Any, scale: float = 1.0, unit: str = "", digits: int = 2) -> str:
    if v is None or (isinstance(v, float) and math.isnan(v)):
        return "-"
    return f"{v * scale:.{digits}f}{unit}"


def _fmt_value(v: Any) -> str:
    if isinstance(v, list) and len(v) == 2 and all(isinstance(x, float) for x in v):
        return f"[{v[0]:.4g}, {v[1]:.4g})"
    return "(none)" if v is None else str(v)


def markdown(summary: dict[str, Any]) -> str:
    """The summary as Markdown tables: one per axis, and the pooled line."""
    head = ("| {axis} | runs | balanced | failed | settle median | settle p90 | max abs x median |\n"
            "|---|---|---|---|---|---|---|")
    out = []

    def line(label: str, s: dict[str, Any]) -> str:
        share = "-" if s["balanced_share"] is None else f"{s['balanced']} ({s['balanced_share'] * 100:.0f} %)"
        return (f"| {label} | {s['runs']} | {share} | {s['failed']} | {_fmt(s['settle_median_s'], unit=' s')} | "
                f"{_fmt(s['settle_p90_s'], unit=' s')} | {_fmt(s['max_abs_x_median_m'], 1e3, ' mm', 0)} |")

    for axis, entries in {**summary["by_axis"], **summary["binned"]}.items():
        out.append(head.format(axis=axis))
        out.extend(line(_fmt_value(e["value"]), e) for e in entries)
        out.append("")
    out.append(head.format(axis="all runs"))
    out.append(line("all", summary["all"]))
    if "kind_report" in summary:
        import importlib

        kr = summary["kind_report"]
        out.extend(["", importlib.import_module(kr["module"]).markdown(kr), ""])
    worst = summary.get("not_balanced", [])
    if worst:
        out.append(f"\nnot balanced ({len(worst)}; the first {min(len(worst), MAX_LISTED)}):")
        for w in worst[:MAX_LISTED]:
            point = ", ".join(f"{k}={_short(v)}" for k, v in w.items() if k not in ("run", "outcome"))
            out.append(f"- run {w['run']} ({point or 'base'}): {w['outcome']}")
    return "\n".join(out)


MAX_LISTED = 10


def _short(v: Any) -> str:
    return f"{v:.4g}" if isinstance(v, float) else str(v)


def plot(rows: Sequence[dict[str, Any]], axes: Sequence[str], path: str, *, title: str = "",
         binned_axes: Sequence[str] = ()) -> None:
    """Success rate against each numeric swept axis, and the histogram of settle times, to ``path``."""
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    numeric = [a for a in axes if all(isinstance(r.get(a), (int, float)) and not isinstance(r.get(a), bool)
                                      for r in rows)]
    n = len(numeric) + 1
    cols = min(n, 3)
    rows_n = math.ceil(n / cols)
    fig, grid = plt.subplots(rows_n, cols, figsize=(4.4 * cols, 3.3 * rows_n), squeeze=False)
    axs = list(grid.flat)
    for ax in axs[n:]:
        ax.set_visible(False)
    for ax, axis in zip(axs, numeric):
        few = axis not in binned_axes and _distinct(rows, axis) <= 12
        entries = by_axis(rows, [axis])[axis] if few else _binned(rows, axis)
        entries = [e for e in entries if e["runs"]]
        xs = [e["value"] if not isinstance(e["value"], list) else sum(e["value"]) / 2 for e in entries]
        ys = [100 * (e["balanced_share"] or 0.0) for e in entries]
        ax.plot(xs, ys, "o-")
        ax.set_xlabel(axis)
        ax.set_ylabel("balanced [%]")
        ax.set_ylim(-5, 105)
        ax.grid(True, alpha=0.3)
    settle = [r["settle_time_s"] for r in rows if r.get("balanced") is True and
              isinstance(r.get("settle_time_s"), (int, float))]
    ax = axs[n - 1]
    ax.hist(settle, bins=30)
    ax.set_xlabel("settle time [s] (balanced runs)")
    ax.set_ylabel("runs")
    if title:
        fig.suptitle(title)
    fig.tight_layout()
    fig.savefig(path, dpi=110)
    plt.close(fig)
