"""Statistics of ``hil bench``: distributions, stall episodes, deadline misses, latency pairing, frame loss.

Pure functions over timestamps [s] (numpy arrays or lists); reports are in microseconds. Nothing here
reads a clock, so every figure is tested on synthetic timestamps with known distributions.

Conventions
-----------
- Period error of a cycle: actual start minus its scheduled (absolute) start.
- A *stall episode* is a run of consecutive cycles late by more than one period that contains a cycle
  late by more than ``stall_gap`` or a gap between two starts over ``stall_gap`` (the VM froze): it is
  counted apart, and its cycles are left out of the distribution.
- A *deadline miss* is, outside stall episodes, a cycle starting more than one period late or a
  deadline for which no cycle started at all (the loop skipped it after an overrun).
"""

from __future__ import annotations

import math
from collections import defaultdict, deque
from typing import Any

import numpy as np

HIST_EDGES_US = (0.0, 1.0, 2.0, 5.0, 10.0, 20.0, 50.0, 100.0, 200.0, 500.0, 1e3, 2e3, 5e3, 1e4, 1e5, math.inf)


def dist_us(values_s: Any) -> dict[str, Any]:
    """p50, p90, p99, p99.9, max [µs], the count ``n`` and a histogram of ``values_s`` [s].

    NaNs are dropped. The histogram has bins :data:`HIST_EDGES_US` plus ``below`` (values < 0).
    """
    from hil.node.telemetry import percentiles_us

    v = np.asarray(values_s, dtype=float)
    v = v[np.isfinite(v)]
    return {"n": int(v.size), **percentiles_us(v), "hist": histogram_us(v * 1e6)}


def histogram_us(v_us: np.ndarray) -> dict[str, Any]:
    """Counts of ``v_us`` [µs] in the bins [edges[i], edges[i+1]); ``below`` counts values < 0."""
    edges = np.asarray(HIST_EDGES_US)
    counts, _ = np.histogram(v_us[v_us >= 0], bins=edges)
    return {"edges_us": list(HIST_EDGES_US), "counts": [int(c) for c in counts], "below": int(np.sum(v_us < 0))}


def stall_mask(lateness: np.ndarray, gaps: np.ndarray, period: float, stall_gap: float) -> np.ndarray:
    """True for cycles inside a stall episode (see module docstring).

    ``lateness[i]`` [s] of cycle i; ``gaps[i]`` [s] from the start of cycle i-1 to that of i (gaps[0]
    is 0). Returns a boolean array like ``lateness``.
    """
    n = lateness.size
    mask = np.zeros(n, dtype=bool)
    seed = (lateness > stall_gap) | (gaps > stall_gap)
    late = lateness > period
    i = 0
    while i < n:
        if not (late[i] or seed[i]):
            i += 1
            continue
        j = i
        while j + 1 < n and late[j + 1] and not seed[j + 1]:
            j += 1
        if seed[i:j + 1].any():
            mask[i:j + 1] = True
        i = j + 1
    return mask


def episodes(mask: np.ndarray) -> list[tuple[int, int]]:
    """(first, last) index of each run of True in ``mask``."""
    out: list[tuple[int, int]] = []
    i, n = 0, mask.size
    while i < n:
        if mask[i]:
            j = i
            while j + 1 < n and mask[j + 1]:
                j += 1
            out.append((i, j))
            i = j + 1
        else:
            i += 1
    return out


def loop_stats(scheduled: Any, started: Any, period: float, *, stall_gap: float = 0.010) -> dict[str, Any]:
    """Period error, deadline misses and stall episodes of a run from its scheduled and actual starts [s].

    Skipped deadlines are inferred from the spacing of the scheduled starts (a multiple of ``period``).
    Returns the distribution outside stalls (``period_error_us``), the one of all cycles
    (``period_error_all_us``), ``misses`` (late + skipped, outside stalls), ``miss_rate`` (over the
    deadlines outside stalls), and ``stalls`` (episodes, cycles and skipped deadlines inside them,
    longest [ms], windows [s]).
    """
    sch = np.asarray(scheduled, dtype=float)
    act = np.asarray(started, dtype=float)
    n = sch.size
    lateness = act - sch
    gaps = np.zeros(n)
    if n > 1:
        gaps[1:] = np.diff(act)
    mask = stall_mask(lateness, gaps, period, stall_gap)
    skipped_after = np.zeros(n, dtype=int)
    if n > 1:
        skipped_after[:-1] = np.maximum(np.rint(np.diff(sch) / period).astype(int) - 1, 0)
    # a skip after cycle i belongs to a stall when cycle i or the next is in one (the stall caused it)
    skip_in_stall = mask.copy()
    if n > 1:
        skip_in_stall[:-1] |= mask[1:]
    late_misses = int(np.sum((lateness > period) & ~mask))
    skip_misses = int(np.sum(skipped_after[~skip_in_stall]))
    deadlines_out = int(np.sum(~mask)) + skip_misses
    eps = episodes(mask)
    windows = [(float(sch[a]), float(act[b])) for a, b in eps]
    longest = max((float(max(lateness[a:b + 1].max(), gaps[a:b + 1].max())) for a, b in eps), default=0.0)
    return {
        "cycles": int(n),
        "period_error_us": dist_us(lateness[~mask]),
        "period_error_all_us": dist_us(lateness),
        "misses": late_misses + skip_misses,
        "late_cycles": late_misses,
        "skipped_deadlines": skip_misses,
        "miss_rate": (late_misses + skip_misses) / deadlines_out if deadlines_out else 0.0,
        "stalls": {"episodes": len(eps), "cycles": int(mask.sum()),
                   "skipped_deadlines": int(np.sum(skipped_after[skip_in_stall])),
                   "longest_ms": longest * 1e3, "windows_s": windows},
    }


def latency_samples_stats(latencies: Any, period: float, *, stall_gap: float = 0.010) -> dict[str, Any]:
    """Stall-aware statistics of wake-up latencies [s] of a periodic timer (cyclictest's samples).

    Sample i is scheduled at i * period; its start is that plus its latency. Same rules as
    :func:`loop_stats`.
    """
    lat = np.asarray(latencies, dtype=float)
    sch = np.arange(lat.size) * period
    return loop_stats(sch, sch + lat, period, stall_gap=stall_gap)


def in_windows(t: np.ndarray, windows: list[tuple[float, float]], pad: float = 0.0) -> np.ndarray:
    """True where ``t`` [s] lies inside one of ``windows`` (start, end) [s], widened by ``pad``."""
    out = np.zeros(t.shape, dtype=bool)
    for a, b in windows:
        out |= (t >= a - pad) & (t <= b + pad)
    return out


def pair_first(src_t: Any, src_key: Any, dst_t: Any, dst_key: Any, *, modulo: int = 256,
               max_delay: float = 0.1) -> tuple[np.ndarray, np.ndarray]:
    """Pair each source event with the first destination event that carries its key.

    Used for encoder frame (key: sample counter) -> command frame (key: SampleRef). Events are
    merged by time; a destination event answers the newest source event with the same key sent
    before it, if that one is unanswered and at most ``max_delay`` [s] old (counters wrap at
    ``modulo``). Returns (source times, destination times) of the pairs [s].
    """
    s_t, s_k = np.asarray(src_t, float), np.asarray(src_key, int) % modulo
    d_t, d_k = np.asarray(dst_t, float), np.asarray(dst_key, int) % modulo
    events = sorted([(t, 0, k) for t, k in zip(s_t, s_k)] + [(t, 1, k) for t, k in zip(d_t, d_k)])
    newest: dict[int, float] = {}
    answered: set[float] = set()
    a, b = [], []
    for t, kind, k in events:
        if kind == 0:
            newest[k] = t
        else:
            ts = newest.get(k)
            if ts is not None and ts not in answered and t - ts <= max_delay:
                answered.add(ts)
                a.append(ts)
                b.append(t)
    return np.asarray(a), np.asarray(b)


def frame_loss(tx: list[tuple[float, int, bytes]], rx: list[tuple[float, int, bytes]], *, late_after: float,
               names: dict[int, str] | None = None, end: float | None = None,
               windows: list[tuple[float, float]] | None = None) -> dict[str, dict[str, int]]:
    """Frames sent, received, lost and late per ID, matching ``(time, id, data)`` records FIFO by content.

    A frame is late when it arrived more than ``late_after`` [s] after it was sent; frames sent
    after ``end`` [s] (still in flight when the run stopped) are not counted; late frames whose
    flight overlaps a stall window are counted as ``late_in_stall``.
    """
    names = names or {}
    pending: dict[tuple[int, bytes], deque[float]] = defaultdict(deque)
    out: dict[str, dict[str, int]] = defaultdict(lambda: {"sent": 0, "received": 0, "lost": 0, "late": 0,
                                                          "late_in_stall": 0})
    for t, i, d in tx:
        if end is not None and t > end:
            continue
        pending[(i, bytes(d))].append(t)
        out[names.get(i, f"0x{i:03X}")]["sent"] += 1
    for t, i, d in rx:
        q = pending.get((i, bytes(d)))
        if not q:
            continue
        ts = q.popleft()
        row = out[names.get(i, f"0x{i:03X}")]
        row["received"] += 1
        if t - ts > late_after:
            stalled = windows is not None and any(a - late_after <= t and ts <= b for a, b in windows)
            row["late_in_stall" if stalled else "late"] += 1
    for row in out.values():
        row["lost"] = row["sent"] - row["received"]
    return dict(out)


def check_thresholds(result: dict[str, Any], *, max_p99_us: float | None = None, max_miss_rate: float | None = None,
                     max_latency_p99_us: float | None = None) -> list[str]:
    """The thresholds ``result`` (one bench case) fails, as readable lines; empty when it meets them all."""
    fails = []
    p99 = result["loop"]["period_error_us"]["p99"]
    if max_p99_us is not None and not p99 <= max_p99_us:
        fails.append(f"period error p99 {p99:.1f} us > {max_p99_us:g} us")
    rate = result["loop"]["miss_rate"]
    if max_miss_rate is not None and not rate <= max_miss_rate:
        fails.append(f"miss rate {rate:.2e} > {max_miss_rate:g}")
    lat = result["latency"]["sensor_to_command_us"]["p99"]
    if max_latency_p99_us is not None and not lat <= max_latency_p99_us:
        fails.append(f"sensor-to-command latency p99 {lat:.1f} us > {max_latency_p99_us:g} us")
    return fails
