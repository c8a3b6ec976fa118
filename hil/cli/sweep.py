"""``hil sweep``: a sweep of lock-step runs from a TOML file, on a process pool or a Dask cluster."""

from __future__ import annotations

import argparse
from typing import Any

from hil.cli.args import EXIT_NOT_BALANCED, EXIT_OK, check_output_path, dumps_json, int_in, plot_suffixes
from hil.cli.batch import add_backend_arguments
from hil.cli.progress import add_progress_arguments, progress_wanted
from hil.cli.signals import stop_signals


def register(sub: Any) -> argparse.ArgumentParser:
    """Add ``sweep`` to ``hil``'s subparsers."""
    s = sub.add_parser("sweep", help="many lock-step runs from a sweep file, on local cores or a Dask cluster",
                       description="Run every point of SPEC (TOML: [sweep], [grid], [random]; see hil/sweep/spec.py) "
                                   "and stream one CSV row per run to -o.")
    s.add_argument("spec", metavar="SPEC.toml", help="the sweep file")
    s.add_argument("-o", "--output", metavar="ROWS.csv", required=True, help="rows, written as runs finish")
    add_backend_arguments(s, default_workers=None)
    s.add_argument("--resume", action="store_true", help="continue the sweep in -o: run only what it lacks")
    s.add_argument("--limit", type=int_in(1, 10**7), default=None, help="run at most this many (new) runs")
    s.add_argument("--plot", metavar="FILE.png", help="success rate per swept axis, settle-time histogram")
    s.add_argument("--json", action="store_true", help="print the summary as JSON")
    s.add_argument("--dry-run", action="store_true", help="check the sweep and print its runs; run nothing")
    add_progress_arguments(s)
    s.set_defaults(func=cmd_sweep)
    return s


class SweepProgress:
    """The sweep's status line (:class:`hil.cli.progress.Progress`): runs done of all, failures, time left."""

    def __init__(self, name: str, total: int, enabled: bool) -> None:
        from hil.cli.progress import Progress

        self.bar = Progress(f"sweep {name}", total, enabled=enabled)
        self._done = 0

    def __call__(self, done: int, total: int, failed: int, elapsed: float) -> None:
        if self._done == 0 and done:  # resumed rows count as done from the start
            self.bar.done = max(0, done - 1)
        self._done = done
        self.bar.step(f"{done} done, {failed} failed")

    def close(self) -> None:
        self.bar.close()


def cmd_sweep(args: argparse.Namespace) -> int:
    """``hil sweep``: exit 0 when every run finished without an error (or a stop signal ended the sweep:
    its rows so far are in -o, the summary says partial, ``--resume`` continues it), 1 when some raised."""
    from hil.sweep import report, spec
    from hil.sweep.backends import make_backend
    from hil.sweep.engine import run_sweep
    from hil.sweep.execute import check_runs, columns_of
    from hil.sweep.store import RowWriter

    sweep = spec.load(args.spec)
    kinds = {r.kind for r in sweep.runs}
    if len(kinds) > 1:
        raise spec.SweepError(f"{args.spec}: runs of several kinds ({', '.join(sorted(kinds))}) in one file")
    check_runs(sweep.runs)
    check_output_path("-o", args.output, {".csv"})
    if args.plot:
        check_output_path("--plot", args.plot, plot_suffixes())
    columns = columns_of(sweep.runs[0].kind, sweep.axes)
    if args.dry_run:
        for r in sweep.runs:
            print(r.run_id, dict(r.point), f"seed {r.seed}")
        print(f"{len(sweep.runs)} runs; columns: {', '.join(columns)}")
        return EXIT_OK
    writer = RowWriter(args.output, columns, resume=args.resume)
    with stop_signals() as flag:
        try:
            backend = make_backend(args.workers, args.scheduler)
        except BaseException:
            writer.close()
            raise
        progress = SweepProgress(sweep.name, len(sweep.runs), progress_wanted(args))
        try:
            res = run_sweep(sweep, backend, writer, progress=progress, limit=args.limit)
        finally:
            progress.close()
        flag.finish()
    summary = report.summarize(res.rows, sweep.axes, sweep.random_axes)
    out = {"sweep": sweep.name, "runs": res.total, "done": len(res.rows), "partial": res.partial,
           "stopped_by": res.stopped_by or None, "resumed": res.resumed, "failed_runs": res.failed,
           "backend": res.backend, "workers": res.workers, "wall_s": res.wall_s, "output": args.output,
           "summary": summary}
    if args.plot and res.rows:
        report.plot(res.rows, sweep.axes, args.plot, title=f"hil sweep {sweep.name}: {len(res.rows)} runs",
                    binned_axes=sweep.random_axes)
    if args.json:
        print(dumps_json(out))
    else:
        print(report.markdown(summary))
        state = f"partial: stopped by {res.stopped_by}; " if res.stopped_by else ("partial: " if res.partial else "")
        print(f"\n{state}{len(res.rows)}/{res.total} runs ({res.resumed} resumed), {len(res.failed)} failed, "
              f"{res.wall_s:.1f} s on {res.backend} ({res.workers} workers); rows in {args.output}")
    if res.stopped_by:
        return EXIT_OK
    return EXIT_NOT_BALANCED if res.failed else EXIT_OK
