"""A labelled batch of sweep runs as a long command runs it: on the backend its options name, with a progress
line, under the stop-signal convention of :mod:`hil.cli.signals` (a stop keeps the rows that finished).

Used by ``hil faults`` and the realism table; ``hil sweep`` streams to a file instead (:mod:`hil.sweep.engine`).
"""

from __future__ import annotations

import argparse
from collections.abc import Sequence
from dataclasses import dataclass, field
from typing import Any

from hil.cli.args import int_in
from hil.cli.progress import Progress, progress_wanted
from hil.cli.signals import Interrupted, StopFlag
from hil.sweep.spec import RunSpec


def add_backend_arguments(p: argparse.ArgumentParser, *, default_workers: int | None = 1) -> None:
    """``--workers N`` or ``--scheduler tcp://HOST:PORT`` (one of them): where the runs go."""
    default = ("default 1: in this process; the rows are the same" if default_workers == 1 else
               "default: the cores available; 1 runs in this process")
    where = p.add_mutually_exclusive_group()
    where.add_argument("--workers", type=int_in(1, 1024), default=default_workers,
                       help=f"local worker processes ({default})")
    where.add_argument("--scheduler", metavar="tcp://HOST:PORT", help="a running Dask distributed scheduler")


@dataclass
class Batch:
    """What a batch gave: the rows by run id, the signal that stopped it (None: it ran to the end), and the
    backend's name and worker count."""

    rows: dict[str, dict[str, Any]] = field(default_factory=dict)
    stopped_by: str | None = None
    backend: str = "-"
    workers: int = 1


def run_batch(flag: StopFlag, args: argparse.Namespace, task: str, specs: Sequence[RunSpec],
              labels: Sequence[str]) -> Batch:
    """Run ``specs`` (``labels[i]`` names ``specs[i]`` in the progress line) on the backend of ``args``
    (``--workers``/``--scheduler``) inside the caller's :func:`hil.cli.signals.stop_signals` block ``flag``;
    a stop signal ends it with the rows so far. The backend is closed (its workers ended) on every way out."""
    from hil.sweep.backends import make_backend
    from hil.sweep.execute import run_one

    out = Batch()
    backend = None
    try:
        with flag.held():  # the pool's PIDs are known before a signal can end the command
            backend = make_backend(args.workers, args.scheduler)
        out.backend, out.workers = backend.name, getattr(backend, "workers", 1)
        with Progress(task, len(specs), enabled=progress_wanted(args)) as progress:
            progress.update(0, labels[0] if labels else "")
            for row in backend.rows(run_one, specs):
                out.rows[row["run"]] = row
                running = next((label for s, label in zip(specs, labels) if s.run_id not in out.rows), "")
                progress.update(len(out.rows), running)
    except Interrupted:
        out.stopped_by = flag.name
    finally:
        if backend is not None:
            backend.close()
    return out
