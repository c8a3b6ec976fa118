"""``hil check``: bring-up of a rig before the motor is enabled."""

from __future__ import annotations

import argparse
from typing import Any

from hil.cli.args import (
    EXIT_NOT_BALANCED,
    EXIT_OK,
    add_bus_arguments,
    add_params_arguments,
    bus_options_from_args,
    dumps_json,
    params_from_args,
    positive,
)
from hil.cli.signals import stop_signals


def register(sub: Any) -> argparse.ArgumentParser:
    """Add ``check`` to ``hil``'s subparsers."""
    c = sub.add_parser("check", help="bring-up check of a rig: frames, rates, encoders, driver; --motor-test")
    add_params_arguments(c)
    add_bus_arguments(c)
    c.add_argument("--duration", type=positive, default=3.0, help="seconds to listen (default 3)")
    c.add_argument("--motor-test", action="store_true", help="then pulse the motor and check the direction")
    c.add_argument("--volts", type=positive, default=1.5,
                   help="motor-test voltage [V] (default 1.5), at most driver.v_limit")
    c.add_argument("--pulse", type=positive, default=0.2,
                   help="motor-test pulse length [s] (default 0.2), capped so the cart cannot pass the soft limit")
    c.add_argument("--json", action="store_true", help="machine-readable report")
    c.set_defaults(func=cmd_check)
    return c


def check_options_from_args(args: argparse.Namespace) -> Any:
    """The :class:`hil.app.check.CheckOptions` of ``hil check``'s options."""
    from hil.app.check import CheckOptions

    return CheckOptions(bus=bus_options_from_args(args), duration=args.duration, motor_test=args.motor_test,
                        volts=args.volts, pulse=args.pulse)


def cmd_check(args: argparse.Namespace) -> int:
    """``hil check``: exit 0 when the rig looks right (or a stop signal ended it: 0 V, disable), 1 when it does
    not, 2 on bad input (a motor test beyond its caps), before the bus opens."""
    from hil.app.check import check_motor_test_inputs, format_report, run_check

    p = params_from_args(args)
    opts = check_options_from_args(args)
    if opts.motor_test:
        check_motor_test_inputs(p, opts.volts, opts.pulse)
    with stop_signals(raise_=False) as flag:  # polled: the check ends with 0 V / disable, then reports
        report = run_check(p, opts, should_stop=flag.is_set)
        report["interrupted_by"] = flag.name
        flag.finish()
        print(dumps_json(report) if args.json else format_report(report))
    if report["partial"]:
        return EXIT_OK
    return EXIT_OK if report["ok"] else EXIT_NOT_BALANCED
