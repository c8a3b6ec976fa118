"""Per-cycle telemetry of the controller: a bounded window in memory, running statistics over the whole
run, and the telemetry file, streamed as the run goes.

A record per cycle: time, mode, measured theta and x, the estimate, the command, the sample's age
at use and the compute time of each stage (read, estimate, control, write); ``hil sim`` adds the rig's
true state and the applied voltage. Memory stays flat however long the run: only the last
``window`` rows are kept (enough for a plot), and every summary figure comes from :class:`RunStats`,
updated row by row. The file is CSV with a header, so any tool reads it back; ``hil plot`` does. Rows
are written as they complete and the file is flushed at least every :data:`FLUSH_PERIOD_S` of run time:
a crash loses at most the last second.
"""

from __future__ import annotations

import csv
import math
from collections import deque
from pathlib import Path
from typing import IO

import numpy as np

from hil.control.angles import wrap_angle
from hil.control.controller import Mode

COLUMNS = (
    "t", "mode", "theta_meas", "x_meas", "theta_est", "theta_dot_est", "x_est", "x_dot_est",
    "voltage", "enable", "sample_counter", "sample_age", "t_read", "t_estimate", "t_control", "t_write",
)
TRUTH_COLUMNS = ("theta_true", "theta_dot_true", "x_true", "x_dot_true")
APPLIED_COLUMN = "applied_voltage"  # the voltage the (simulated) driver applies [V]
SIM_COLUMNS = (*COLUMNS, *TRUTH_COLUMNS, APPLIED_COLUMN)

DEFAULT_WINDOW_S = 30.0  # run time kept in memory for the plot [s]
FLUSH_PERIOD_S = 1.0  # the telemetry file is flushed at least this often, in run time [s]

_BALANCING = int(Mode.BALANCING)
_TWO_PI = 2.0 * math.pi
_log10 = math.log10
_SETTLE_BAND = math.radians(0.5)  # as hil.app.outcome.SETTLE_BAND (the node layer sits below app)


class LogHistogram:
    """Counts of positive values [s] in log-spaced bins (``per_decade`` a decade from ``lo`` to ``hi``):
    percentiles of any number of samples in fixed memory, within half a bin (about 0.6 % at 200 a
    decade); values outside the range fall in the end bins, whose exact extremes are kept."""

    def __init__(self, lo: float = 1e-8, hi: float = 100.0, per_decade: int = 200) -> None:
        self.lo, self.per_decade = lo, per_decade
        self._log_lo = math.log10(lo)
        self.counts = [0] * (round(math.log10(hi / lo) * per_decade) + 1)
        self.n = 0
        self.min = math.inf
        self.max = -math.inf

    def add(self, v: float) -> None:
        """Count ``v`` (NaN is ignored)."""
        if v != v:  # NaN
            return
        self.n += 1
        if v < self.min:
            self.min = v
        if v > self.max:
            self.max = v
        i = int((_log10(v) - self._log_lo) * self.per_decade) if v > self.lo else 0
        counts = self.counts
        counts[i if i < len(counts) else -1] += 1

    def percentile(self, q: float) -> float:
        """The ``q`` th percentile (0-100) of the values counted: the centre of its bin, clamped to the
        smallest and largest value seen; NaN if none."""
        if self.n == 0:
            return math.nan
        rank = max(1, math.ceil(q / 100.0 * self.n))
        i = int(np.searchsorted(np.cumsum(self.counts), rank))
        centre = 10 ** (self._log_lo + (i + 0.5) / self.per_decade)
        return float(min(max(centre, self.min), self.max))

    def percentiles_us(self) -> dict[str, float]:
        """p50, p90, p99, p99.9 and max, in microseconds (NaN if empty), as :func:`percentiles_us`."""
        out = {f"p{q:g}": self.percentile(q) * 1e6 for q in (50, 90, 99, 99.9)}
        out["max"] = self.max * 1e6 if self.n else math.nan
        return out


class RunStats:
    """Every summary figure of a run, updated one telemetry row at a time (fixed memory).

    The angle and position judged are the truth where rows carry it (``hil sim``) and the estimate
    otherwise (``hil run``).
    """

    def __init__(self, *, truth: bool) -> None:
        self.truth = truth
        self.rows = 0
        self.rows_with_sample = 0  # rows whose cycle had an encoder sample
        self.t_first = math.nan
        self.t_last = math.nan
        self.max_abs_theta = math.nan
        self.max_abs_x = math.nan
        self.final_theta = math.nan
        self.final_x = math.nan
        self.max_abs_voltage = math.nan
        self.min_abs_theta_meas = math.inf  # closest the measured angle came to upright [rad] (the catch test)
        self.min_abs_x_meas = math.inf  # and the measured cart position to the centre [m]
        self.settled_since: float | None = None  # time [s] since which |theta| stayed inside the band
        self.compute = LogHistogram()
        self.sample_age = LogHistogram()
        self.balancing_rows = 0
        self._err_sq = [0.0, 0.0, 0.0, 0.0]  # squared estimate errors while balancing (theta, theta_dot, x, x_dot)

    def add(self, row: tuple) -> None:
        """One complete row (:data:`COLUMNS`, then :data:`TRUTH_COLUMNS` and the applied voltage with truth)."""
        t = row[0]
        rows = self.rows
        if rows == 0:
            self.t_first = t
            self.max_abs_theta = self.max_abs_x = self.max_abs_voltage = 0.0
        self.rows = rows + 1
        self.t_last = t
        if row[10] >= 0:
            self.rows_with_sample += 1
            a = abs(row[2])
            if a < self.min_abs_theta_meas:
                self.min_abs_theta_meas = a
            a = abs(row[3])
            if a < self.min_abs_x_meas:
                self.min_abs_x_meas = a
        truth = self.truth
        theta = row[16] if truth else row[4]  # the estimate runs over the full circle while swinging
        theta = wrap_angle(theta)
        x = row[18] if truth else row[6]
        self.final_theta, self.final_x = theta, x
        a = abs(theta)
        if a > self.max_abs_theta:
            self.max_abs_theta = a
        b = abs(x)
        if b > self.max_abs_x:
            self.max_abs_x = b
        b = abs(row[8])
        if b > self.max_abs_voltage:
            self.max_abs_voltage = b
        if a >= _SETTLE_BAND:
            self.settled_since = None
        elif self.settled_since is None:
            self.settled_since = t
        self.compute.add(row[12] + row[13] + row[14] + row[15])
        self.sample_age.add(row[11])
        if truth and row[1] == _BALANCING:
            self.balancing_rows += 1
            e = self._err_sq
            d = math.remainder(row[4] - row[16], _TWO_PI)  # the truth counts whole turns (a far-side swing-up)
            e[0] += d * d
            d = row[5] - row[17]
            e[1] += d * d
            d = row[6] - row[18]
            e[2] += d * d
            d = row[7] - row[19]
            e[3] += d * d

    def settle_time(self) -> float | None:
        """From the first row until |theta| stays below the settle band to the end [s]; None if it never
        does (or the last row is outside it)."""
        return None if self.settled_since is None else self.settled_since - self.t_first

    def estimate_rms_error(self) -> dict[str, float]:
        """RMS of estimate minus truth while balancing, per state (rad, rad/s, m, m/s); empty without."""
        if not self.truth or self.balancing_rows == 0:
            return {}
        names = ("theta", "theta_dot", "x", "x_dot")
        return {n: math.sqrt(s / self.balancing_rows) for n, s in zip(names, self._err_sq)}


class Telemetry:
    """Rows appended per cycle (plain tuples, cheap on the hot path); the last ``window`` rows kept,
    :class:`RunStats` over all of them, and each row streamed to ``sink`` (a text file) once complete.

    A row is complete when the next one starts (``hil sim`` adds the truth to the last row in between,
    :meth:`add_truth`) or at :meth:`close`.
    """

    def __init__(self, window: int | None = None, *, truth: bool = False, sink: IO[str] | None = None) -> None:
        self.columns = SIM_COLUMNS if truth else COLUMNS
        self.window: deque[tuple] = deque(maxlen=window)
        self.stats = RunStats(truth=truth)
        self.sink = sink
        self._width = len(self.columns)
        self._fmt = ",".join(["%.9g"] * len(self.columns)) + "\n"
        self._next_flush = -math.inf
        self._open = False  # the last row is not yet retired
        if sink is not None:
            sink.write(",".join(self.columns) + "\n")

    @classmethod
    def open(cls, path: str | Path | None, *, period: float, window_s: float = DEFAULT_WINDOW_S,
             truth: bool = False) -> Telemetry:
        """Telemetry of a loop of ``period`` [s] keeping ``window_s`` [s], streaming to ``path`` if given."""
        sink = open(path, "w", newline="", encoding="utf-8") if path else None  # noqa: SIM115 (closed in close)
        return cls(window=max(1, math.ceil(window_s / period)), truth=truth, sink=sink)

    @property
    def rows(self) -> deque[tuple]:
        """The rows in the window, oldest first."""
        return self.window

    @property
    def count(self) -> int:
        """Rows appended over the whole run."""
        return self.stats.rows + self._open

    def append(self, row: tuple) -> None:
        """One cycle's row, in :data:`COLUMNS` order."""
        if self._open:
            self._retire(self.window[-1])
        self.window.append(row)
        self._open = True

    def add_truth(self, truth: tuple[float, float, float, float], applied: float) -> None:
        """The rig's true state (theta [rad], theta_dot [rad/s], x [m], x_dot [m/s]) and applied voltage [V]
        at the last row (``hil sim``)."""
        window = self.window
        window[-1] = (*window[-1], *truth, applied)

    def _retire(self, row: tuple) -> None:
        n = self._width
        if len(row) < n:  # a row whose truth never came: NaN there
            row = (*row, *([math.nan] * (n - len(row))))
        self.stats.add(row)
        sink = self.sink
        if sink is not None:
            sink.write(self._fmt % row)
            if row[0] >= self._next_flush:
                sink.flush()
                self._next_flush = row[0] + FLUSH_PERIOD_S

    def close(self) -> None:
        """Retire the last row and close the file (idempotent)."""
        if self._open:
            self._retire(self.window[-1])
            self._open = False
        if self.sink is not None:
            self.sink.close()
            self.sink = None

    def window_note(self) -> str:
        """" (the last N s of M s)" when the window holds less than the whole run, else "" (for plot titles)."""
        if self.count <= len(self.window) or not self.window:
            return ""
        shown, run = self.window[-1][0] - self.window[0][0], self.stats.t_last - self.stats.t_first
        return f" (the last {shown:.0f} s of {run:.0f} s)"

    @property
    def truth(self) -> list[tuple[float, ...]]:
        """The window's true states (theta, theta_dot, x, x_dot), oldest first (``hil sim``)."""
        return [r[16:20] for r in self.window if len(r) > 16]

    def array(self) -> dict[str, np.ndarray]:
        """Column name -> array over the window (truth columns too when recorded)."""
        n = len(self.columns)
        rows = [r if len(r) == n else (*r[:len(COLUMNS)], *([math.nan] * (n - len(COLUMNS)))) for r in self.window]
        if not rows:
            return {c: np.zeros(0) for c in self.columns}
        data = np.asarray(rows, dtype=float)
        return {c: data[:, i] for i, c in enumerate(self.columns)}

    def write_csv(self, path: str | Path) -> None:
        """Write the window as a telemetry file (CSV with header)."""
        cols = self.array()
        names = list(cols)
        with open(path, "w", newline="", encoding="utf-8") as fh:
            w = csv.writer(fh)
            w.writerow(names)
            for i in range(len(cols["t"])):
                w.writerow([f"{cols[k][i]:.9g}" for k in names])


def read_csv(path: str | Path) -> dict[str, np.ndarray]:
    """Read a telemetry file back into column arrays (numpy's C reader: a file of hours, millions of rows,
    costs its numbers' 8 bytes each, not Python objects); ValueError for a malformed file, StopIteration for
    an empty one."""
    import warnings

    with open(path, encoding="utf-8") as fh:
        first = fh.readline()
        if not first:
            raise StopIteration("empty file")
        header = first.strip().split(",")
        with warnings.catch_warnings():
            warnings.simplefilter("ignore", UserWarning)  # a header without rows: no data, not an error
            try:
                data = np.loadtxt(fh, delimiter=",", dtype=float, ndmin=2)
            except ValueError as err:  # numpy's advice after the ';' is for programmers
                raise ValueError(str(err).split(";")[0]) from None
    if data.size == 0:
        data = np.zeros((0, len(header)))
    if data.shape[1] != len(header):
        raise ValueError(f"{data.shape[1]} values a row under a header of {len(header)} columns")
    return {name: data[:, i] for i, name in enumerate(header)}


def percentiles_us(values: np.ndarray | list[float]) -> dict[str, float]:
    """p50, p90, p99, p99.9 and max of ``values`` [s], in microseconds."""
    v = np.asarray(values, dtype=float)
    v = v[np.isfinite(v)]
    if v.size == 0:
        return {"p50": math.nan, "p90": math.nan, "p99": math.nan, "p99.9": math.nan, "max": math.nan}
    q = np.percentile(v, [50, 90, 99, 99.9]) * 1e6
    return {"p50": float(q[0]), "p90": float(q[1]), "p99": float(q[2]), "p99.9": float(q[3]),
            "max": float(v.max() * 1e6)}
