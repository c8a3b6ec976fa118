"""The sweep engine: every run of a :class:`Sweep` on a backend, each row to the file as it arrives.

:func:`run_sweep` skips runs the file already holds (resume), streams the rest through the backend,
writes each row as it arrives and reports progress through a callback. A ``KeyboardInterrupt`` (SIGINT,
or the stop signals of :mod:`hil.cli.signals`, which raise one naming the signal) ends it cleanly: the
backend is closed (pool workers ended by PID, Dask futures cancelled), the rows so far stay on disk, and
the result is marked partial.
"""

from __future__ import annotations

import time
from collections.abc import Callable
from dataclasses import dataclass, field
from typing import Any

from hil.sweep.backends import Backend
from hil.sweep.execute import run_one
from hil.sweep.spec import RunSpec, Sweep
from hil.sweep.store import RowWriter

Progress = Callable[[int, int, int, float], None]  # done, total, failed, elapsed [s]


@dataclass
class SweepResult:
    """The rows (resumed and new, by run id), whether the sweep ended before its last run, and why."""

    rows: list[dict[str, Any]]
    total: int
    partial: bool = False
    stopped_by: str = ""
    resumed: int = 0
    wall_s: float = 0.0
    backend: str = ""
    workers: int = 1
    failed: list[str] = field(default_factory=list)


def map_rows(backend: Backend, specs: list[RunSpec]) -> list[dict[str, Any]]:
    """The rows of ``specs`` in their order, run on ``backend`` (left open: rounds of an adaptive search
    reuse it). Run ids must be distinct."""
    rows = {row["run"]: row for row in backend.rows(run_one, specs)}
    return [rows[s.run_id] for s in specs]


def run_sweep(sweep: Sweep, backend: Backend, writer: RowWriter, *, progress: Progress | None = None,
              limit: int | None = None) -> SweepResult:
    """Run what ``writer`` does not hold yet (at most ``limit`` runs); rows sorted by run id."""
    todo = [r for r in sweep.runs if r.run_id not in writer.done]
    if limit is not None:
        todo = todo[:limit]
    rows = dict(writer.done)
    res = SweepResult(rows=[], total=len(sweep.runs), resumed=len(writer.done), backend=backend.name,
                      workers=getattr(backend, "workers", 1))
    failed = sum(1 for r in rows.values() if r.get("error"))
    t0 = time.perf_counter()
    if progress:
        progress(len(rows), res.total, failed, 0.0)
    try:
        for row in backend.rows(run_one, todo):
            writer.write(row)
            rows[row["run"]] = row
            failed += bool(row.get("error"))
            if progress:
                progress(len(rows), res.total, failed, time.perf_counter() - t0)
    except KeyboardInterrupt as stop:
        res.stopped_by = getattr(stop, "signal", "SIGINT")
    finally:
        backend.close()
        writer.close()
    res.wall_s = time.perf_counter() - t0
    res.rows = [rows[k] for k in sorted(rows)]
    res.partial = len(rows) < res.total
    res.failed = [r["run"] for r in res.rows if r.get("error")]
    return res
