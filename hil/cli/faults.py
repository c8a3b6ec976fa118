"""``hil faults``: every fault scenario in lock-step, with its outcome.

SIGINT or SIGTERM ends it after the rows that finished: printed, marked partial, exit 0."""

from __future__ import annotations

import argparse
from typing import Any

from hil.cli.args import EXIT_NOT_BALANCED, EXIT_OK, add_params_arguments, dumps_json, params_from_args
from hil.cli.progress import Progress, add_progress_arguments, progress_wanted
from hil.cli.signals import Interrupted, stop_signals


def register(sub: Any) -> argparse.ArgumentParser:
    """Add ``faults`` to ``hil``'s subparsers."""
    fa = sub.add_parser("faults", help="run every fault scenario in lock-step and print the outcome table")
    add_params_arguments(fa)
    fa.add_argument("--seed", type=int, default=1, help="random seed of the faults")
    fa.add_argument("--json", action="store_true", help="machine-readable rows")
    add_progress_arguments(fa)
    fa.set_defaults(func=cmd_faults)
    return fa


def cmd_faults(args: argparse.Namespace) -> int:
    """``hil faults``: exit 0 when every scenario ended as a safe rig must (or a signal stopped it), 1 otherwise."""
    from hil.control.design import make_design
    from hil.suites.faults import SCENARIOS, markdown, run_scenario

    p = params_from_args(args)
    rows: list[dict[str, Any]] = []
    stopped_by = None
    with stop_signals() as flag:
        try:
            design = make_design(p, kind="voltage")
            with Progress("hil faults", len(SCENARIOS), enabled=progress_wanted(args)) as progress:
                for sc in SCENARIOS:
                    progress.step(sc.label)
                    rows.append(run_scenario(p, design, sc, seed=args.seed))
        except Interrupted:
            stopped_by = flag.name
        flag.finish()  # from here on a signal only lets the output complete
        not_run = [sc.label for sc in SCENARIOS[len(rows):]]
        if args.json:
            print(dumps_json({"rows": rows, "partial": stopped_by is not None, "interrupted_by": stopped_by,
                              "not_run": not_run}))
        else:
            print(markdown(rows))
            if stopped_by:
                print(f"partial: stopped by {stopped_by} after {len(rows)} of {len(SCENARIOS)} scenarios; "
                      f"not run: {', '.join(not_run)}")
    if stopped_by:
        return EXIT_OK
    return EXIT_OK if all(r["ok"] and r["records_complete"] for r in rows) else EXIT_NOT_BALANCED
