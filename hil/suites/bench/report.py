"""Figures of one ``hil bench`` case from its raw records, and the reports: a table, JSON, a PNG.

:func:`case_figures` turns loop timing, telemetry and both sides' frame records into the case's result
(all times in µs); :func:`table` prints cases side by side; :func:`plot` draws the histograms and the
period error over time.
"""

from __future__ import annotations

import math
from typing import Any

import numpy as np

from hil.suites.bench.stats import dist_us, frame_loss, in_windows, latency_samples_stats, loop_stats, pair_first


def _select(records: list[tuple], *, rx: int, frame_id: int, field: str, backend: bool = False) -> tuple[np.ndarray,
                                                                                                      np.ndarray]:
    """(times, values of record ``field``) of the frames on ``frame_id`` sent (rx 0) or received (rx 1),
    decoded with the protocol's codec; frames that do not decode are left out."""
    from hil.errors import ProtocolError
    from hil.protocol import default_codec

    codec = default_codec()
    rows = []
    for r in records:
        if r[1] == rx and r[2] == frame_id:
            try:
                rows.append((r[4] if backend else r[0], getattr(codec.decode(frame_id, r[3]), field)))
            except ProtocolError:
                continue
    if not rows:
        return np.zeros(0), np.zeros(0, dtype=int)
    t, k = zip(*rows)
    return np.asarray(t, float), np.asarray(k, int)


def _latency(src: tuple[np.ndarray, np.ndarray], dst: tuple[np.ndarray, np.ndarray], windows: list,
             pad: float) -> tuple[dict[str, Any], int]:
    a, b = pair_first(src[0], src[1], dst[0], dst[1])
    if a.size == 0:
        return dist_us([]), 0
    stalled = in_windows(a, windows, pad) | in_windows(b, windows, pad)
    return dist_us((b - a)[~stalled]), int(stalled.sum())


def case_figures(c: dict[str, Any], raw: dict[str, Any], cyc_lat: np.ndarray | None, period: float,
                 notes: list[str]) -> dict[str, Any]:
    """The measured figures of one case (see docs/timing.md for each definition)."""
    from hil.protocol import default_codec

    codec = default_codec()
    enc_id, cmd_id = codec.frame_id("EncoderSample"), codec.frame_id("MotorCommand")
    timing = raw["timing"]
    loop = loop_stats(timing.scheduled, timing.started, period, stall_gap=c["stall_gap"])
    windows = loop["stalls"]["windows_s"]
    tel = raw["telemetry"]
    stages = {s: dist_us(tel[f"t_{s}"]) for s in ("read", "estimate", "control", "write")}
    total = tel["t_read"] + tel["t_estimate"] + tel["t_control"] + tel["t_write"]
    compute = {**stages, "stages_total": dist_us(total), "cycle": dist_us(timing.compute)}

    ctl, rig = raw["ctl"], raw["rig"]
    enc_tx = _select(rig, rx=0, frame_id=enc_id, field="counter")
    enc_arrival = _select(ctl, rx=1, frame_id=enc_id, field="counter", backend=True)
    cmd_tx = _select(ctl, rx=0, frame_id=cmd_id, field="sample_ref")
    cmd_rx = _select(rig, rx=1, frame_id=cmd_id, field="sample_ref")
    counters = tel["sample_counter"].astype(int)
    new = np.ones(counters.size, dtype=bool)
    new[1:] = counters[1:] != counters[:-1]
    new &= counters >= 0
    use = (tel["t"][new], counters[new])
    latency: dict[str, Any] = {}
    excluded: dict[str, int] = {}
    for name, src, dst in (("sample_age_us", enc_arrival, use), ("receive_to_command_us", enc_arrival, cmd_tx),
                           ("sensor_to_command_us", enc_tx, cmd_tx), ("sensor_to_actuator_us", enc_tx, cmd_rx)):
        latency[name], excluded[name] = _latency(src, dst, windows, period)
    latency["excluded_in_stalls"] = excluded
    latency["cycles_without_new_sample"] = int(np.sum(~new))

    names = {i: n for n, i in codec.ids.items()}
    t_end = float(timing.started[-1]) - 0.05 if timing.cycles else None
    tx = [(r[0], r[2], r[3]) for r in rig + ctl if r[1] == 0]
    rx = [(r[0], r[2], r[3]) for r in rig + ctl if r[1] == 1]
    frames = frame_loss(tx, rx, late_after=period, names=names, end=t_end, windows=windows)

    out: dict[str, Any] = {
        "label": c.get("label", ""), "setup": c["setup"], "scenario": c["scenario"], "rate_hz": c["rate"],
        "tuning": c["tuning"], "openblas1": c["openblas1"], "lead_us": c["lead_us"],
        "bus_load_pct": c["bus_load_pct"] if "bus" in c["scenario"] else 0.0,
        "loop": {k: v for k, v in loop.items()}, "compute_us": compute, "latency": latency, "frames": frames,
        "final_mode": raw.get("final_mode"), "reason": raw.get("reason"), "notes": notes,
        "rig_host_stalls": len(raw.get("rig_stalls") or []) or raw.get("rig_summary", {}).get("host_stalls", {}),
    }
    out["loop"]["stalls"] = {**loop["stalls"], "windows_s": windows[:50]}
    if raw.get("bus_load"):
        out["bus_load"] = raw["bus_load"]
    if cyc_lat is not None and cyc_lat.size:
        cs = latency_samples_stats(cyc_lat, period, stall_gap=c["stall_gap"])
        cs["stalls"].pop("windows_s", None)
        out["cyclictest"] = {"available": True, **cs}
        lp, cp = loop["period_error_us"], cs["period_error_us"]
        out["ratio"] = {"p50": lp["p50"] / cp["p50"] if cp["p50"] > 0 else math.inf,
                        "p99": lp["p99"] / cp["p99"] if cp["p99"] > 0 else math.inf}
    else:
        out["cyclictest"] = {"available": False}
        out["ratio"] = {"p50": math.nan, "p99": math.nan}
    out["series"] = _series(timing)
    return out


def _series(timing: Any, max_points: int = 4000) -> dict[str, list[float]]:
    """Period error over time, thinned to ``max_points`` (the maximum of each bucket kept) for the plot."""
    t = np.asarray(timing.started, float)
    if t.size == 0:
        return {"t_s": [], "period_error_us": []}
    e = (t - np.asarray(timing.scheduled, float)) * 1e6
    t = t - t[0]
    if t.size > max_points:
        step = math.ceil(t.size / max_points)
        n = t.size // step * step
        t = t[:n:step]
        e = e[:n].reshape(-1, step).max(axis=1)
    return {"t_s": [round(float(v), 6) for v in t], "period_error_us": [round(float(v), 3) for v in e]}


def requirement_checks(r: dict[str, Any]) -> dict[str, Any]:
    """The issue's figures for one case: period p99 ≤ 2× cyclictest's, latency p99 ≤ 200 µs, compute p50 ≤ 50 µs."""
    ratio = r["ratio"]["p99"]
    return {
        "p99_within_2x_cyclictest": bool(ratio <= 2.0) if math.isfinite(ratio) else None,
        "latency_p99_le_200us": bool(r["latency"]["sensor_to_command_us"]["p99"] <= 200.0),
        "compute_p50_le_50us": bool(r["compute_us"]["stages_total"]["p50"] <= 50.0),
    }


def _fmt(v: float, digits: int = 1) -> str:
    return "-" if v is None or (isinstance(v, float) and math.isnan(v)) else f"{v:.{digits}f}"


def tuning_label(t: dict[str, Any], openblas1: bool = False) -> str:
    """Short text of a tuning dict: ``spin200 slack1 fifo80 cpu1 gc prealloc blas1`` or ``none``."""
    parts = []
    if t.get("spin"):
        parts.append(f"spin{t['spin'] * 1e6:g}")
    if t.get("timer_slack_ns") is not None:
        parts.append(f"slack{t['timer_slack_ns']}")
    if t.get("fifo_priority") is not None:
        parts.append(f"fifo{t['fifo_priority']}")
    if t.get("cpus"):
        parts.append("cpu" + ",".join(map(str, t["cpus"])))
    if t.get("gc_freeze"):
        parts.append("gc")
    if t.get("prealloc"):
        parts.append("prealloc")
    if openblas1:
        parts.append("blas1")
    return " ".join(parts) or "none"


def table(results: list[dict[str, Any]]) -> str:
    """A table for people: one row per case (µs)."""
    head = (f"{'case':34s} {'cyc':>6s} {'pe50':>6s} {'pe99':>7s} {'pe999':>7s} {'ct50':>5s} {'ct99':>6s} "
            f"{'r50':>5s} {'r99':>5s} {'miss':>5s} {'stall':>5s} {'lat50':>6s} {'lat99':>6s} {'act99':>6s} "
            f"{'age99':>6s} {'cmp50':>5s} {'cmp99':>6s} {'lost':>5s} {'late':>5s}")
    lines = [head]
    for r in results:
        if "error" in r:
            lines.append(f"{r.get('label', '?'):34s} ERROR {r['error']}")
            continue
        lp, cy, lat = r["loop"]["period_error_us"], r["cyclictest"], r["latency"]
        cp = cy.get("period_error_us", {}) if cy.get("available") else {}
        lost = sum(v["lost"] for v in r["frames"].values())
        late = sum(v["late"] for v in r["frames"].values())
        lines.append(
            f"{r['label'][:34]:34s} {r['loop']['cycles']:6d} {_fmt(lp['p50']):>6s} {_fmt(lp['p99']):>7s} "
            f"{_fmt(lp['p99.9']):>7s} {_fmt(cp.get('p50', math.nan)):>5s} {_fmt(cp.get('p99', math.nan)):>6s} "
            f"{_fmt(r['ratio']['p50'], 2):>5s} {_fmt(r['ratio']['p99'], 2):>5s} {r['loop']['misses']:5d} "
            f"{r['loop']['stalls']['episodes']:5d} {_fmt(lat['sensor_to_command_us']['p50']):>6s} "
            f"{_fmt(lat['sensor_to_command_us']['p99']):>6s} {_fmt(lat['sensor_to_actuator_us']['p99']):>6s} "
            f"{_fmt(lat['sample_age_us']['p99']):>6s} {_fmt(r['compute_us']['stages_total']['p50']):>5s} "
            f"{_fmt(r['compute_us']['stages_total']['p99']):>6s} {lost:5d} {late:5d}")
    lines.append("pe: loop period error outside stalls; ct: cyclictest's; r: ratio loop/cyclictest; miss: deadline "
                 "misses outside stalls; stall: episodes (>10 ms); lat: encoder send -> command send; act99: encoder "
                 "send -> rig's receipt of the command; age99: encoder arrival -> cycle start; cmp: read+estimate+"
                 "control+write; lost/late: frames (late: > 1 period in flight, outside stalls). All in us.")
    return "\n".join(lines)


def plot(results: list[dict[str, Any]], path: str) -> None:
    """Histograms (period error, sensor-to-command latency, compute) per case and period error over time."""
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    ok = [r for r in results if "error" not in r]
    fig, axes = plt.subplots(2, 2, figsize=(13, 8))
    panels = [(axes[0][0], lambda r: r["loop"]["period_error_us"], "period error outside stalls [us]"),
              (axes[0][1], lambda r: r["latency"]["sensor_to_command_us"], "sensor-to-command latency [us]"),
              (axes[1][0], lambda r: r["compute_us"]["stages_total"], "compute (4 stages) [us]")]
    for ax, get, title in panels:
        for r in ok:
            h = get(r)["hist"]
            edges = np.asarray([*h["edges_us"][:-1], h["edges_us"][-2] * 10])
            edges[0] = 0.1
            ax.stairs(np.asarray(h["counts"]) / max(1, sum(h["counts"])), edges, label=r["label"][:40])
        ax.set_xscale("log")
        ax.set_yscale("log")
        ax.set_title(title)
        ax.set_ylabel("fraction of cycles")
    ax = axes[1][1]
    for r in ok:
        s = r["series"]
        ax.plot(s["t_s"], np.maximum(np.asarray(s["period_error_us"]), 0.1), lw=0.6, label=r["label"][:40])
    ax.set_yscale("log")
    ax.set_xlabel("time [s]")
    ax.set_title("period error over time [us] (bucket maxima)")
    axes[0][0].legend(fontsize=6)
    fig.tight_layout()
    fig.savefig(path, dpi=110)
    plt.close(fig)
