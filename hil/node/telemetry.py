"""Per-cycle telemetry of the controller, its summary statistics, and the telemetry file format.

A record per cycle: time, mode, measured theta and x, the estimate, the command, the sample's age
at use and the compute time of each stage (read, estimate, control, write). The file is CSV with a
header, so any tool reads it back; ``hil plot`` does.
"""

from __future__ import annotations

import csv
import math
from dataclasses import dataclass, field
from pathlib import Path

import numpy as np

COLUMNS = (
    "t", "mode", "theta_meas", "x_meas", "theta_est", "theta_dot_est", "x_est", "x_dot_est",
    "voltage", "enable", "sample_counter", "sample_age", "t_read", "t_estimate", "t_control", "t_write",
)
TRUTH_COLUMNS = ("theta_true", "theta_dot_true", "x_true", "x_dot_true")


@dataclass
class Telemetry:
    """Rows appended per cycle (plain tuples, cheap on the hot path); arrays on demand."""

    rows: list[tuple] = field(default_factory=list)
    truth: list[tuple[float, float, float, float]] = field(default_factory=list)
    applied: list[float] = field(default_factory=list)  # the voltage the (simulated) driver applies [V]

    def append(self, row: tuple) -> None:
        """One cycle's row, in :data:`COLUMNS` order."""
        self.rows.append(row)

    def array(self) -> dict[str, np.ndarray]:
        """Column name -> array (truth columns too when recorded)."""
        if not self.rows:
            return {c: np.zeros(0) for c in COLUMNS}
        data = np.asarray(self.rows, dtype=float)
        out = {c: data[:, i] for i, c in enumerate(COLUMNS)}
        if len(self.truth) == len(self.rows):
            tr = np.asarray(self.truth, dtype=float)
            out.update({c: tr[:, i] for i, c in enumerate(TRUTH_COLUMNS)})
        if len(self.applied) == len(self.rows):
            out["applied_voltage"] = np.asarray(self.applied, dtype=float)
        return out

    def write_csv(self, path: str | Path) -> None:
        """Write the telemetry file (CSV with header)."""
        cols = self.array()
        names = list(cols)
        with open(path, "w", newline="", encoding="utf-8") as fh:
            w = csv.writer(fh)
            w.writerow(names)
            for i in range(len(self.rows)):
                w.writerow([f"{cols[n][i]:.9g}" for n in names])


def read_csv(path: str | Path) -> dict[str, np.ndarray]:
    """Read a telemetry file back into column arrays."""
    with open(path, newline="", encoding="utf-8") as fh:
        r = csv.reader(fh)
        header = next(r)
        data = np.asarray([[float(v) for v in row] for row in r], dtype=float).reshape(-1, len(header))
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
