"""``hil``: the controller's command line. Each subcommand is parse -> build -> run -> report.

Exit codes: 0 the run ended balanced (or the command succeeded), 1 it did not (safe stop, fall),
2 usage or configuration errors (bad parameters, a design that must not run, a bus that cannot open).
Each subcommand lives in its own module of :mod:`hil.cli` with ``register(subparsers)``, which adds its
parser and sets ``func`` to the function that runs it.
"""

from __future__ import annotations

import argparse
import sys
from collections.abc import Sequence

from hil.cli import bench, check, design, faults, identify, params, plot, run, sim, sweep
from hil.cli.args import EXIT_USAGE, Parser, run_with_closed_pipe_ok
from hil.errors import HilError

SUBCOMMANDS = (design, sim, run, faults, bench, check, identify, plot, params, sweep)


def build_parser() -> argparse.ArgumentParser:
    """The ``hil`` argument parser."""
    parser = Parser(prog="hil", description="Inverted-pendulum HIL controller: design, simulate, run on CAN.")
    sub = parser.add_subparsers(dest="command", required=True, parser_class=Parser)
    for module in SUBCOMMANDS:
        module.register(sub)
    return parser


def main(argv: Sequence[str] | None = None) -> int:
    """Entry point of ``hil``."""
    args = build_parser().parse_args(argv)

    def run() -> int:
        try:
            return args.func(args)
        except HilError as err:
            print(f"hil {args.command}: error: {err}", file=sys.stderr)
            return EXIT_USAGE

    return run_with_closed_pipe_ok(run)


if __name__ == "__main__":  # pragma: no cover
    sys.exit(main())
