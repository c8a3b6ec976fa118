"""``hil faults``: every fault scenario in lock-step, with its outcome, on the sweep engine.

The scenarios are runs of the sweep kind ``fault`` (:func:`hil.suites.faults.scenario_specs`): in this
process by default, on ``--workers N`` local processes or on the Dask cluster at ``--scheduler``; the rows
are the same. SIGINT or SIGTERM ends it after the rows that finished: printed in the table's order, marked
partial, exit 0 (pool workers ended by PID, Dask futures cancelled)."""

from __future__ import annotations

import argparse
from typing import Any

from hil.cli.args import (
    EXIT_NOT_BALANCED,
    EXIT_OK,
    add_params_arguments,
    dumps_json,
    params_from_args,
)
from hil.cli.batch import add_backend_arguments, run_batch
from hil.cli.progress import add_progress_arguments
from hil.cli.signals import stop_signals


def register(sub: Any) -> argparse.ArgumentParser:
    """Add ``faults`` to ``hil``'s subparsers."""
    fa = sub.add_parser("faults", help="run every fault scenario in lock-step and print the outcome table")
    add_params_arguments(fa)
    fa.add_argument("--rig-set", dest="rig_overrides", action="append", default=[], metavar="SECTION.KEY=VALUE",
                    help="change the simulated rig alone (the design keeps --params/--set; repeatable)")
    fa.add_argument("--ideal-timing", action="store_true", help="no bus timing: frames and commands act at once")
    fa.add_argument("--seed", type=int, default=1, help="random seed of the faults")
    fa.add_argument("--json", action="store_true", help="machine-readable rows")
    add_backend_arguments(fa)
    add_progress_arguments(fa)
    fa.set_defaults(func=cmd_faults)
    return fa


def cmd_faults(args: argparse.Namespace) -> int:
    """``hil faults``: exit 0 when every scenario ended as a safe rig must (or a signal stopped it), 1 otherwise."""
    from hil.suites.faults import SCENARIOS, markdown, scenario_specs, table_row
    from hil.sweep.execute import check_runs

    params_from_args(args)
    specs = scenario_specs(args.params, tuple(args.overrides), tuple(args.rig_overrides), seed=args.seed,
                           ideal_timing=args.ideal_timing)
    check_runs(specs)
    with stop_signals() as flag:
        batch = run_batch(flag, args, "hil faults", specs, [sc.label for sc in SCENARIOS])
        done, stopped_by = batch.rows, batch.stopped_by
        flag.finish()  # from here on a signal only lets the output complete
        rows = [table_row({"fault": sc.label, **done[s.run_id]}) for s, sc in zip(specs, SCENARIOS)
                if s.run_id in done]
        not_run = [sc.label for s, sc in zip(specs, SCENARIOS) if s.run_id not in done]
        if args.json:
            print(dumps_json({"rows": rows, "partial": stopped_by is not None, "interrupted_by": stopped_by,
                              "not_run": not_run, "rig_set": list(args.rig_overrides), "set": list(args.overrides),
                              "params": args.params, "ideal_timing": args.ideal_timing}))
        else:
            print(markdown(rows))
            if stopped_by:
                print(f"partial: stopped by {stopped_by} after {len(rows)} of {len(SCENARIOS)} scenarios; "
                      f"not run: {', '.join(not_run)}")
    if stopped_by:
        return EXIT_OK
    return EXIT_OK if all(not r.get("error") and r["ok"] and r["records_complete"] for r in rows) else EXIT_NOT_BALANCED
