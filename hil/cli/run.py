"""``hil run``: the controller against a rig on any python-can bus."""

from __future__ import annotations

import argparse
import sys
from typing import Any

from hil.cli.args import (
    EXIT_NOT_BALANCED,
    EXIT_OK,
    add_bus_arguments,
    add_params_arguments,
    add_tuning_arguments,
    bus_options_from_args,
    check_run_outputs,
    install_stop_signals,
    params_from_args,
    positive,
    tuning_from_args,
)
from hil.cli.design import add_design_arguments, design_from_args
from hil.cli.report import print_summary, print_swing_up


def register(sub: Any) -> argparse.ArgumentParser:
    """Add ``run`` to ``hil``'s subparsers."""
    r = sub.add_parser("run", help="run the controller against a rig on a CAN bus")
    add_params_arguments(r)
    add_design_arguments(r, frozen=True)
    add_bus_arguments(r)
    r.add_argument("--duration", type=positive, default=None, help="seconds to run (default: until SIGINT)")
    r.add_argument("--json", action="store_true", help="print the summary as JSON")
    r.add_argument("--trace", metavar="FILE", help="CAN trace (python-can logger; suffix .log/.asc/.blf)")
    r.add_argument("--telemetry", metavar="FILE.csv", help="per-cycle telemetry file, written as the run goes")
    r.add_argument("--plot", metavar="FILE.png", help="plot the run (the last 30 s)")
    r.add_argument("--quiet", action="store_true", help="no waiting-for-the-rig line on stderr")
    add_tuning_arguments(r)
    r.add_argument("--recover", action="store_true",
                   help="after stale encoder data or a limit, safe-stop and wait: catch again when fresh data "
                        "and an upright pendulum come back (driver faults, bus errors and foreign senders stay "
                        "latched)")
    r.add_argument("--swing-up", action="store_true",
                   help="swing the pendulum up from hanging and catch it, within limits.swing_* (docs/swing-up.md)")
    r.set_defaults(func=cmd_run)
    return r


def run_options_from_args(args: argparse.Namespace) -> Any:
    """The :class:`hil.app.run.RunOptions` of ``hil run``'s options."""
    from hil.app.run import RunOptions

    lead = None if args.lead_us is None or args.lead_us < 0 else args.lead_us * 1e-6
    status = not getattr(args, "quiet", False) and sys.stderr.isatty()
    return RunOptions(bus=bus_options_from_args(args), duration=args.duration, trace=args.trace,
                      recover=args.recover, tuning=tuning_from_args(args), lead=lead,
                      telemetry=getattr(args, "telemetry", None), status=status, swing_up=args.swing_up)


def cmd_run(args: argparse.Namespace) -> int:
    """``hil run``."""
    from hil.app.run import run_controller

    check_run_outputs(args)
    p = params_from_args(args)
    d = design_from_args(args, p, "voltage")
    opts = run_options_from_args(args)
    stop_reason = install_stop_signals()
    summary, node = run_controller(p, d, opts, should_stop=lambda: stop_reason[0] if stop_reason else False)
    if stop_reason:
        summary["interrupted_by"] = stop_reason[0]
    if args.plot:
        from hil.app.plot import plot_run

        plot_run(node.telemetry.array(), args.plot, title=f"hil run: {p.name}{node.telemetry.window_note()}",
                 cartpole=p.cartpole)
    print_summary(summary, args.json)
    if not args.json:
        print_swing_up(summary)
    if stop_reason and summary["final_mode"] != "fault":
        return EXIT_OK
    return EXIT_OK if summary["balanced"] else EXIT_NOT_BALANCED
