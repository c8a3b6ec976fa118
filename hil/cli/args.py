"""What every command line of the project shares; a leaf that imports no command.

The parser class (exit code 2 and one clear line on a usage error), the number parsers, the options
for parameters, the bus (python-can's conventions) and the loop's tuning with the readers that turn them
into typed values, the stop signals, and the exit codes. ``hil``'s subcommands and ``firmware-sim`` use it.
"""

from __future__ import annotations

import argparse
import dataclasses
import json
import math
import os
import signal
import sys
from collections.abc import Callable, Collection
from pathlib import Path
from typing import Any

from hil import params as params_mod
from hil.errors import HilError
from hil.timing.tuning import BEST_TUNING, Tuning
from hil.transport.bus import BusOptions, parse_bus_kwargs

EXIT_OK, EXIT_NOT_BALANCED, EXIT_USAGE = 0, 1, 2

# Nominal (arbitration-phase) bitrate [bit/s]: 5 kbit/s is the slowest adapters offer, 1 Mbit/s the
# ISO 11898-1 maximum (classic CAN and the FD arbitration phase alike).
BITRATE_RANGE = (5_000, 1_000_000)
# CAN FD data-phase bitrate [bit/s]: adapters offer up to 12 Mbit/s.
DATA_BITRATE_RANGE = (5_000, 12_000_000)
# The loop's rate [Hz]: each cycle carries two frames (encoder sample in, motor command out), a classic
# 8-byte frame with worst-case bit stuffing is ~135 bits, i.e. ~135 us at 1 Mbit/s: 2 * 135 us = 270 us
# per cycle -> at most 1 / 270 us ~ 3703 Hz, rounded down.
MAX_LOOP_RATE_HZ = 3700.0
MIN_LOOP_RATE_HZ = 1.0
# The longest simulated run of ``hil sim`` [s]: one day.
MAX_SIM_DURATION_S = 24 * 3600.0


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


def non_negative(text: str) -> float:
    """A finite number >= 0."""
    v = _number(text, positive=False)
    if v < 0:
        raise argparse.ArgumentTypeError(f"expected a number >= 0, got {text!r}")
    return v


def int_in(lo: int, hi: int, unit: str = "") -> Callable[[str], int]:
    """A parser of an integer within ``[lo, hi]`` (``unit`` names it in the message)."""
    def parse(text: str) -> int:
        try:
            v = int(text)
        except ValueError:
            raise argparse.ArgumentTypeError(f"expected an integer, got {text!r}") from None
        if not lo <= v <= hi:
            raise argparse.ArgumentTypeError(f"expected an integer {lo}..{hi}{unit}, got {text!r}")
        return v
    return parse


def number_in(lo: float, hi: float, unit: str = "") -> Callable[[str], float]:
    """A parser of a finite number within ``[lo, hi]`` (``unit`` names it in the message)."""
    def parse(text: str) -> float:
        v = _number(text, positive=False)
        if not lo <= v <= hi:
            raise argparse.ArgumentTypeError(f"expected a number {lo:g}..{hi:g}{unit}, got {text!r}")
        return v
    return parse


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
    g.add_argument("-b", "--bitrate", type=int_in(*BITRATE_RANGE, " bit/s"), default=None,
                   help="bitrate [bit/s] where the backend sets it")
    g.add_argument("--fd", action="store_true", help="CAN FD")
    g.add_argument("--data-bitrate", type=int_in(*DATA_BITRATE_RANGE, " bit/s"), default=None,
                   help="CAN FD data-phase bitrate [bit/s]")
    g.add_argument("--bus-kwargs", metavar="KEY=VALUE", action="append", default=[],
                   help="extra backend arguments (repeatable); values are Python literals or strings")
    g.add_argument("--ignore-config", action="store_true",
                   help="ignore python-can config files and CAN_* variables (hermetic runs)")


def bus_options_from_args(args: argparse.Namespace) -> BusOptions:
    """The :class:`BusOptions` of :func:`add_bus_arguments` options; :class:`hil.errors.BusError` if bad."""
    if args.data_bitrate is not None and not args.fd:
        raise HilError("--data-bitrate is the CAN FD data phase's bitrate: add --fd, or drop --data-bitrate")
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
        t.add_argument("--spin-us", type=non_negative, default=None, help="spin this long before each deadline [us]")
    t.add_argument("--timer-slack-ns", type=int_in(0, 10**9, " ns"), default=None, help="timer slack [ns]")
    t.add_argument("--fifo", type=int, default=None, metavar="PRIO", help="SCHED_FIFO priority 1-99 (needs root)")
    t.add_argument("--cpu", default=None, metavar="N[,M]", help="pin the loop to these CPUs")
    if loop:
        t.add_argument("--lead-us", type=finite, default=100.0,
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


# -- JSON ------------------------------------------------------------------------------------------

def json_safe(obj: Any) -> Any:
    """``obj`` with every NaN or infinite float replaced by None, recursively through dicts, lists and
    tuples; numpy arrays and scalars become lists and Python numbers first."""
    if isinstance(obj, float):
        return obj if math.isfinite(obj) else None
    if isinstance(obj, dict):
        return {k: json_safe(v) for k, v in obj.items()}
    if isinstance(obj, (list, tuple)):
        return [json_safe(v) for v in obj]
    if hasattr(obj, "tolist") and not isinstance(obj, (str, bytes)):  # numpy array or scalar
        return json_safe(obj.tolist())
    return obj


def dumps_json(obj: Any, *, indent: int | None = 2) -> str:
    """Valid JSON (RFC 8259) of ``obj``: no NaN or Infinity (they become null), other objects as str."""
    return json.dumps(json_safe(obj), indent=indent, allow_nan=False, default=str)


# -- checks before a run -------------------------------------------------------------------------

def trace_suffixes() -> frozenset[str]:
    """The file suffixes python-can's ``can.Logger`` writes (``.asc``, ``.blf``, ``.log``, ...), lower case;
    ``.mf4`` only with asammdf installed."""
    import importlib.util

    from can.io import logger

    logger._update_writer_plugins()  # plugins add suffixes the way can.Logger sees them
    out = set(logger.MESSAGE_WRITERS)
    if ".mf4" in out and importlib.util.find_spec("asammdf") is None:
        out.discard(".mf4")
    return frozenset(out)


def plot_suffixes() -> frozenset[str]:
    """The file suffixes matplotlib's ``savefig`` writes (``.png``, ``.pdf``, ``.svg``, ...)."""
    from matplotlib.backend_bases import FigureCanvasBase

    return frozenset(f".{ext}" for ext in FigureCanvasBase.get_supported_filetypes())


def check_output_path(option: str, path: str | os.PathLike[str], suffixes: Collection[str] | None = None,
                      *, gzip_ok: bool = False) -> None:
    """:class:`HilError` naming ``option`` and ``path`` unless a file can be written there: its directory
    exists and is writable, the path is not a directory, and (with ``suffixes``) its suffix is one of them
    (with ``gzip_ok``, also that suffix followed by ``.gz``, as ``can.Logger`` compresses)."""
    p = Path(path)
    if not str(path):
        raise HilError(f"{option}: empty path")
    if p.is_dir():
        raise HilError(f"{option} {path}: is a directory, not a file")
    parent = p.parent
    if not parent.is_dir():
        raise HilError(f"{option} {path}: directory {parent} does not exist")
    if not os.access(parent, os.W_OK | os.X_OK) or (p.exists() and not os.access(p, os.W_OK)):
        raise HilError(f"{option} {path}: not writable")
    if suffixes is not None:
        suffix = p.suffix.lower()
        if gzip_ok and suffix == ".gz" and len(p.suffixes) >= 2:
            suffix = p.suffixes[-2].lower()
        if suffix not in suffixes:
            raise HilError(f"{option} {path}: unknown file type {p.suffix or '(no suffix)'!r}; "
                           f"use one of {', '.join(sorted(suffixes))}")


def check_run_outputs(args: argparse.Namespace) -> None:
    """:func:`check_output_path` on ``--telemetry``, ``--plot`` and ``--trace`` where given (``hil sim``,
    ``hil run``, ``hil bench``): before a bus opens or a run starts."""
    if getattr(args, "telemetry", None):
        check_output_path("--telemetry", args.telemetry)
    if getattr(args, "plot", None):
        check_output_path("--plot", args.plot, plot_suffixes())
    if getattr(args, "trace", None):
        check_output_path("--trace", args.trace, trace_suffixes(), gzip_ok=True)


def check_loop_rate(rate: float, source: str) -> None:
    """:class:`HilError` unless the loop rate [Hz] is within what the bus carries
    (:data:`MIN_LOOP_RATE_HZ`..:data:`MAX_LOOP_RATE_HZ`); ``source`` names the option or parameter."""
    if not MIN_LOOP_RATE_HZ <= rate <= MAX_LOOP_RATE_HZ:
        raise HilError(f"{source} {rate:g} Hz is outside {MIN_LOOP_RATE_HZ:g}..{MAX_LOOP_RATE_HZ:g} Hz "
                       "(two frames per cycle at ~135 us each at 1 Mbit/s)")


def check_x0(x0: float, p: params_mod.RigParams, option: str = "--x0") -> None:
    """:class:`HilError` unless the initial cart position [m] is inside the end stops (+-track.length/2)."""
    stop = p.track.length / 2
    if not abs(x0) < stop:
        raise HilError(f"{option} {x0:g} m is not inside the end stops (+-{stop:g} m, track.length/2)")


# -- stdout ----------------------------------------------------------------------------------------

def run_with_closed_pipe_ok(run: Callable[[], int]) -> int:
    """``run()``'s exit code, and stdout flushed; when the reader of stdout has gone (``hil design | head
    -1``), no BrokenPipeError traceback: stdout goes to devnull (so the interpreter's final flush does not
    fail again, as Python's signal docs recommend) and the code is still the command's (0 if it had none)."""
    code = EXIT_OK
    try:
        code = run()
        sys.stdout.flush()
    except BrokenPipeError:
        devnull = os.open(os.devnull, os.O_WRONLY)
        os.dup2(devnull, sys.stdout.fileno())
    return code


# -- signals ---------------------------------------------------------------------------------------

def install_stop_signals() -> list[str]:
    """SIGINT and SIGTERM append their name to the returned list instead of raising: a run polls it and
    ends in its safe stop."""
    stop: list[str] = []
    for sig in (signal.SIGINT, signal.SIGTERM):
        signal.signal(sig, lambda signum, frame: stop.append(signal.Signals(signum).name))
    return stop
