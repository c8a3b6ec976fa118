"""``hil faults``: every fault scenario in lock-step, with its outcome."""

from __future__ import annotations

import argparse
from typing import Any

from hil.cli.args import EXIT_NOT_BALANCED, EXIT_OK, add_params_arguments, dumps_json, params_from_args


def register(sub: Any) -> argparse.ArgumentParser:
    """Add ``faults`` to ``hil``'s subparsers."""
    fa = sub.add_parser("faults", help="run every fault scenario in lock-step and print the outcome table")
    add_params_arguments(fa)
    fa.add_argument("--seed", type=int, default=1, help="random seed of the faults")
    fa.add_argument("--json", action="store_true", help="machine-readable rows")
    fa.set_defaults(func=cmd_faults)
    return fa


def cmd_faults(args: argparse.Namespace) -> int:
    """``hil faults``: exit 0 when every scenario ended as a safe rig must, 1 otherwise."""
    from hil.control.design import make_design
    from hil.suites.faults import markdown, run_all

    p = params_from_args(args)
    rows = run_all(p, make_design(p, kind="voltage"), seed=args.seed)
    print(dumps_json(rows) if args.json else markdown(rows))
    return EXIT_OK if all(r["ok"] and r["records_complete"] for r in rows) else EXIT_NOT_BALANCED
