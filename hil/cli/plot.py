"""``hil plot``: plot a telemetry file."""

from __future__ import annotations

import argparse
from typing import Any

from hil import params
from hil.cli.args import EXIT_OK, check_output_path, plot_suffixes
from hil.errors import HilError


def register(sub: Any) -> argparse.ArgumentParser:
    """Add ``plot`` to ``hil``'s subparsers."""
    pl = sub.add_parser("plot", help="plot a telemetry file")
    pl.add_argument("telemetry", help="telemetry CSV written by --telemetry")
    pl.add_argument("--output", "-o", required=True, metavar="FILE.png")
    pl.add_argument("--params", metavar="PRESET|FILE", default=None,
                    help="the rig's parameters: a swing-up run's plot then shows the pendulum's energy")
    pl.set_defaults(func=cmd_plot)
    return pl


def cmd_plot(args: argparse.Namespace) -> int:
    """``hil plot``."""
    from hil.app.plot import plot_run
    from hil.node.telemetry import read_csv

    check_output_path("--output", args.output, plot_suffixes())
    cartpole = params.load(args.params).cartpole if args.params else None
    try:
        data = read_csv(args.telemetry)
    except (OSError, ValueError, StopIteration) as err:
        raise HilError(f"cannot read telemetry {args.telemetry}: {err}") from err
    plot_run(data, args.output, title=args.telemetry, cartpole=cartpole)
    return EXIT_OK
