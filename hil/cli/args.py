"""What every command line of the project shares; a leaf that imports no command.

The parser class (exit code 2 and one clear line on a usage error), the number parsers, the options
for parameters, the bus (python-can's conventions) and the loop's tuning with the readers that turn them
into typed values, the stop signals, and the exit codes. ``hil``'s subcommands and ``firmware-sim`` use it.
"""

from __future__ import annotations

import argparse
import dataclasses
import math
import signal
import sys
from collections.abc import Callable
from typing import Any

from hil import params as params_mod
from hil.errors import HilError
from hil.timing.tuning import BEST_TUNING, Tuning
from hil.transport.bus import BusOptions, parse_bus_kwargs

EXIT_OK, EXIT_NOT_BALANCED, EXIT_USAGE = 0, 1, 2


class Parser(argparse.ArgumentParser):
    """argparse that exits with code 2 and one clear line (never a traceback)."""

    def error(self, message: str) -> None:  # type: ignore[override]
        self.print_usage(sys.stderr)
        self.exit(EXIT_USAGE, f"{self.prog}: error: {message}\n")


def floats(n: int) -> Callable[[str], tuple[float, ...]]:
    """A parser of ``n`` finite numbers separated by commas or spaces."""
    def parse(text: str) -> tuple[float, ...]:
        try:
            values = tuple(float(v) for v in text.replace(",", " ").split())
        except ValueError:
            raise argparse.ArgumentTypeError(f"expected {n} numbers, got {text!r}") from None
        if len(values) != n or not all(math.isfinite(v) for v in values):
            raise argparse.ArgumentTypeError(f"expected {n} finite numbers, got {text!r}")
        return values
    return parse


def _number(text: str, *, positive: bool) -> float:
    try:
        v = float(text)
    except ValueError:
        raise argparse.ArgumentTypeError(f"expected a number, got {text!r}") from None
    if not math.isfinite(v) or (positive and v <= 0):
        raise argparse.ArgumentTypeError(f"expected a {'positive' if positive else 'finite'} number, got {text!r}")
    return v


def positive(text: str) -> float:
    """A finite number > 0."""
    return _number(text, positive=True)


def finite(text: str) -> float:
    """A finite number."""
    return _number(text, positive=False)


# -- parameters ------------------------------------------------------------------------------------

def add_params_arguments(p: argparse.ArgumentParser, *, help_text: str = "rig parameters") -> None:
    """``--params PRESET|FILE`` and ``--set SECTION.KEY=VALUE`` (repeatable)."""
    p.add_argument("--params", default="default", metavar="PRESET|FILE",
                   help=f"{help_text}: a preset ({', '.join(params_mod.PRESETS)}) or a TOML file")
    p.add_argument("--set", dest="overrides", action="append", default=[], metavar="SECTION.KEY=VALUE",
                   help="override one parameter, e.g. cartpole.b=0 (repeatable)")


def params_from_args(args: argparse.Namespace) -> params_mod.RigParams:
    """The parameter set of :func:`add_params_arguments` options; :class:`hil.errors.ParamsError` if bad."""
    return params_mod.load(args.params, getattr(args, "overrides", ()))


# -- the bus ---------------------------------------------------------------------------------------

def add_bus_arguments(parser: argparse.ArgumentParser, *, default_interface: str | None = None,
                      default_channel: str | None = None) -> None:
    """python-can-style bus options (``-i``, ``-c``, ``-b``, ``--fd``, ``--data-bitrate``, ``--bus-kwargs``,
    ``--ignore-config``)."""
    g = parser.add_argument_group("CAN bus (python-can conventions)")
    g.add_argument("-i", "--interface", default=default_interface,
                   help="python-can interface: socketcan, virtual, slcan, pcan, kvaser, gs_usb, udp_multicast, ...")
    g.add_argument("-c", "--channel", default=default_channel, help="channel, e.g. vcan0, can0, /dev/ttyACM0")
    g.add_argument("-b", "--bitrate", type=int, default=None, help="bitrate [bit/s] where the backend sets it")
    g.add_argument("--fd", action="store_true", help="CAN FD")
    g.add_argument("--data-bitrate", type=int, default=None, help="CAN FD data-phase bitrate [bit/s]")
    g.add_argument("--bus-kwargs", metavar="KEY=VALUE", action="append", default=[],
                   help="extra backend arguments (repeatable); values are Python literals or strings")
    g.add_argument("--ignore-config", action="store_true",
                   help="ignore python-can config files and CAN_* variables (hermetic runs)")


def bus_options_from_args(args: argparse.Namespace) -> BusOptions:
    """The :class:`BusOptions` of :func:`add_bus_arguments` options; :class:`hil.errors.BusError` if bad."""
    return BusOptions(interface=args.interface, channel=args.channel, bitrate=args.bitrate, fd=args.fd,
                      data_bitrate=args.data_bitrate, ignore_config=args.ignore_config,
                      kwargs=parse_bus_kwargs(args.bus_kwargs))


# -- loop tuning -----------------------------------------------------------------------------------

def add_tuning_arguments(p: argparse.ArgumentParser, *, loop: bool = True) -> Any:
    """Loop tuning options; the default is the best measured tuning (``BEST_TUNING``, docs/timing.md).

    ``loop=False`` gives only the thread settings (timer slack, SCHED_FIFO, CPUs) that a process without
    the control loop (``firmware-sim``) takes. Returns the argument group, for commands that add options
    of their own to it (``hil bench``).
    """
    if not loop:
        t = p.add_argument_group("thread tuning")
    else:
        t = p.add_argument_group("loop tuning (default: the best measured; see docs/timing.md)")
        t.add_argument("--no-tuning", action="store_true", help="plain sleeping, OS defaults")
        t.add_argument("--spin-us", type=float, default=None, help="spin this long before each deadline [us]")
    t.add_argument("--timer-slack-ns", type=int, default=None, help="timer slack [ns]")
    t.add_argument("--fifo", type=int, default=None, metavar="PRIO", help="SCHED_FIFO priority 1-99 (needs root)")
    t.add_argument("--cpu", default=None, metavar="N[,M]", help="pin the loop to these CPUs")
    if loop:
        t.add_argument("--lead-us", type=float, default=100.0,
                       help="lock the cycle's phase this long after the encoder frame's arrival [us] (default 100; "
                            "negative: free-running deadlines, the sample then waits up to a period)")
    return t


def tuning_from_args(args: argparse.Namespace, base: Tuning | None = None) -> Tuning:
    """The :class:`Tuning` of :func:`add_tuning_arguments` options (and ``--[no-]gc-freeze`` and
    ``--[no-]prealloc`` where a command adds them), applied to ``base`` (default: ``BEST_TUNING``, or
    none with ``--no-tuning``). Options a command does not have are left as ``base`` has them;
    :class:`HilError` for a bad value."""
    t = base if base is not None else Tuning() if getattr(args, "no_tuning", False) else BEST_TUNING
    changes: dict[str, Any] = {}
    if getattr(args, "spin_us", None) is not None:
        changes["spin"] = max(0.0, args.spin_us) * 1e-6
    if args.timer_slack_ns is not None:
        changes["timer_slack_ns"] = args.timer_slack_ns if args.timer_slack_ns > 0 else None
    if args.fifo is not None:
        if not 1 <= args.fifo <= 99:
            raise HilError(f"--fifo must be a priority 1-99, got {args.fifo}")
        changes["fifo_priority"] = args.fifo
    if args.cpu:
        try:
            changes["cpus"] = tuple(int(c) for c in args.cpu.split(","))
        except ValueError:
            raise HilError(f"--cpu expects CPU numbers like 1 or 0,1, got {args.cpu!r}") from None
    for key in ("gc_freeze", "prealloc"):
        if getattr(args, key, None) is not None:
            changes[key] = bool(getattr(args, key))
    return dataclasses.replace(t, **changes)


# -- signals ---------------------------------------------------------------------------------------

def install_stop_signals() -> list[str]:
    """SIGINT and SIGTERM append their name to the returned list instead of raising: a run polls it and
    ends in its safe stop."""
    stop: list[str] = []
    for sig in (signal.SIGINT, signal.SIGTERM):
        signal.signal(sig, lambda signum, frame: stop.append(signal.Signals(signum).name))
    return stop
