"""``hil``: the controller's command line. Each subcommand is parse -> build -> run -> report.

Exit codes: 0 the run ended balanced (or the command succeeded), 1 it did not (safe stop, fall),
2 usage or configuration errors (bad parameters, a design that must not run, a bus that cannot open).
"""

from __future__ import annotations

import argparse
import json
import math
import signal
import sys
from collections.abc import Callable, Sequence
from typing import Any

from hil import params as params_mod
from hil.errors import HilError

EXIT_OK, EXIT_NOT_BALANCED, EXIT_USAGE = 0, 1, 2


class _Parser(argparse.ArgumentParser):
    """argparse that exits with code 2 and one clear line (never a traceback)."""

    def error(self, message: str) -> None:  # type: ignore[override]
        self.print_usage(sys.stderr)
        self.exit(EXIT_USAGE, f"{self.prog}: error: {message}\n")


def _floats(n: int) -> Callable[[str], tuple[float, ...]]:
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


def _positive(text: str) -> float:
    return _number(text, positive=True)


def _finite(text: str) -> float:
    return _number(text, positive=False)


def _add_params_args(p: argparse.ArgumentParser) -> None:
    p.add_argument("--params", default="default", metavar="PRESET|FILE",
                   help=f"rig parameters: a preset ({', '.join(params_mod.PRESETS)}) or a TOML file")
    p.add_argument("--set", dest="overrides", action="append", default=[], metavar="SECTION.KEY=VALUE",
                   help="override one parameter, e.g. cartpole.b=0 (repeatable)")


def _add_design_args(p: argparse.ArgumentParser, *, frozen: bool = False) -> None:
    if frozen:
        p.add_argument("--design", metavar="FILE.json", default=None,
                       help="run this frozen design (hil design --json output) instead of designing at start-up")
    p.add_argument("--rate", type=_positive, default=None, help="loop rate [Hz] (default: the params' control.rate)")
    p.add_argument("--q", type=_floats(4), default=None, metavar="Q1,Q2,Q3,Q4",
                   help="diagonal of Q on [theta, theta_dot, x, x_dot] (default 250,0,10,0)")
    p.add_argument("--r", type=_positive, default=None, help="R (default 0.1)")


def add_tuning_arguments(p: argparse.ArgumentParser) -> Any:
    """Loop tuning options; the default is the best measured tuning (hil.timing.BEST_TUNING, docs/timing.md).

    Returns the argument group, for commands that add options of their own to it (``hil bench``).
    """
    t = p.add_argument_group("loop tuning (default: the best measured; see docs/timing.md)")
    t.add_argument("--no-tuning", action="store_true", help="plain sleeping, OS defaults")
    t.add_argument("--spin-us", type=float, default=None, help="spin this long before each deadline [us]")
    t.add_argument("--timer-slack-ns", type=int, default=None, help="timer slack [ns]")
    t.add_argument("--fifo", type=int, default=None, metavar="PRIO", help="SCHED_FIFO priority 1-99 (needs root)")
    t.add_argument("--cpu", default=None, metavar="N[,M]", help="pin the loop to these CPUs")
    t.add_argument("--lead-us", type=float, default=100.0,
                   help="lock the cycle's phase this long after the encoder frame's arrival [us] (default 100; "
                        "negative: free-running deadlines, the sample then waits up to a period)")
    return t


def tuning_from_args(args: argparse.Namespace, base: Any = None) -> Any:
    """The :class:`hil.timing.Tuning` of :func:`add_tuning_arguments` options (and ``--[no-]gc-freeze`` and
    ``--[no-]prealloc`` where a command adds them), applied to ``base`` (default: ``BEST_TUNING``, or
    none with ``--no-tuning``). Options a command does not have are left as ``base`` has them;
    :class:`HilError` for a bad value."""
    import dataclasses

    from hil.timing import BEST_TUNING, Tuning

    t = base if base is not None else Tuning() if args.no_tuning else BEST_TUNING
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


def add_fault_arguments(p: argparse.ArgumentParser) -> None:
    """``--fault NAME[:k=v,...]`` (repeatable) and ``--faults FILE.toml``."""
    from firmware_sim.faults import FAULTS

    p.add_argument("--fault", dest="fault_specs", action="append", default=[], metavar="NAME[:key=value,...]",
                   help=f"inject a fault in the simulated rig (repeatable): {', '.join(FAULTS)}")
    p.add_argument("--faults", dest="fault_file", metavar="FILE.toml", help="a fault scenario ([[fault]] tables)")


def faults_from_args(args: argparse.Namespace) -> list:
    """The faults given by :func:`add_fault_arguments` options."""
    from firmware_sim.faults import load_faults, parse_fault

    faults = [parse_fault(s) for s in args.fault_specs]
    if args.fault_file:
        faults += load_faults(args.fault_file)
    return faults


def build_parser() -> argparse.ArgumentParser:
    """The ``hil`` argument parser."""
    from hil.transport.frame_io import add_bus_arguments

    parser = _Parser(prog="hil", description="Inverted-pendulum HIL controller: design, simulate, run on CAN.")
    sub = parser.add_subparsers(dest="command", required=True, parser_class=_Parser)

    d = sub.add_parser("design", help="print the linear model, LQR gains, poles and Kalman gain")
    _add_params_args(d)
    d.add_argument("--input", choices=params_mod.INPUT_KINDS, default=None, help="model input (default voltage)")
    _add_design_args(d)
    d.add_argument("--json", action="store_true", help="machine-readable output")

    s = sub.add_parser("sim", help="rig + controller in one process on python-can's virtual bus")
    _add_params_args(s)
    _add_design_args(s)
    s.add_argument("--duration", type=_positive, default=5.0, help="simulated seconds (default 5)")
    s.add_argument("--theta0", type=_finite, default=0.2, help="initial pendulum angle from upright [rad]")
    s.add_argument("--x0", type=_finite, default=0.0, help="initial cart position [m]")
    s.add_argument("--lockstep", action="store_true", help="simulated clock: deterministic, as fast as the CPU")
    s.add_argument("--seed", type=int, default=0, help="random seed (disturbances)")
    s.add_argument("--disturbance", type=_finite, default=0.0, help="random force on the cart, std [N]")
    s.add_argument("--json", action="store_true", help="print the summary as JSON")
    s.add_argument("--plot", metavar="FILE.png", help="plot theta, x, V and the estimate against the truth")
    s.add_argument("--trace", metavar="FILE", help="CAN trace (python-can logger; suffix .log/.asc/.blf)")
    s.add_argument("--telemetry", metavar="FILE.csv", help="per-cycle telemetry file")
    add_fault_arguments(s)
    s.add_argument("--recover", action="store_true", help="re-arm after stale data or a limit (see hil run)")
    s.add_argument("--hold", choices=("off", "start", "always"), default="off",
                   help="the simulated assistant holding the pendulum until the driver is enabled (see firmware-sim)")

    r = sub.add_parser("run", help="run the controller against a rig on a CAN bus")
    _add_params_args(r)
    _add_design_args(r, frozen=True)
    add_bus_arguments(r)
    r.add_argument("--duration", type=_positive, default=None, help="seconds to run (default: until SIGINT)")
    r.add_argument("--json", action="store_true", help="print the summary as JSON")
    r.add_argument("--trace", metavar="FILE", help="CAN trace (python-can logger; suffix .log/.asc/.blf)")
    r.add_argument("--telemetry", metavar="FILE.csv", help="per-cycle telemetry file")
    r.add_argument("--plot", metavar="FILE.png", help="plot the run")
    add_tuning_arguments(r)
    r.add_argument("--recover", action="store_true",
                   help="after stale encoder data or a limit, safe-stop and wait: catch again when fresh data "
                        "and an upright pendulum come back (driver faults, bus errors and foreign senders stay "
                        "latched)")

    fa = sub.add_parser("faults", help="run every fault scenario in lock-step and print the outcome table")
    _add_params_args(fa)
    fa.add_argument("--seed", type=int, default=1, help="random seed of the faults")
    fa.add_argument("--json", action="store_true", help="machine-readable rows")

    from hil.suites.bench.command import add_bench_parser
    from hil.app.check import add_check_parser

    add_bench_parser(sub)
    add_check_parser(sub)

    pl = sub.add_parser("plot", help="plot a telemetry file")
    pl.add_argument("telemetry", help="telemetry CSV written by --telemetry")
    pl.add_argument("--output", "-o", required=True, metavar="FILE.png")
    return parser


def _load_params(args: argparse.Namespace) -> params_mod.RigParams:
    p = params_mod.load(args.params)
    return params_mod.override(p, args.overrides) if args.overrides else p


def _make_design(args: argparse.Namespace, p: params_mod.RigParams, kind: str | None = None) -> Any:
    from hil.control.design import design_from_report, make_design

    if getattr(args, "design", None):
        try:
            with open(args.design, encoding="utf-8") as fh:
                d = design_from_report(json.load(fh))
        except (OSError, json.JSONDecodeError) as err:
            raise HilError(f"cannot read design {args.design}: {err}") from None
        if kind and d.model.input != kind:
            raise HilError(f"design {args.design} is for {d.model.input} input; this needs {kind}")
        if args.rate and abs(1.0 / d.dt - args.rate) > 1e-9:
            raise HilError(f"design {args.design} is for {1.0 / d.dt:g} Hz, not --rate {args.rate:g}")
        return d
    return make_design(p, kind=kind or getattr(args, "input", None), rate=args.rate, q=args.q, r=args.r)


def _fmt_matrix(m: Any, indent: str = "    ") -> str:
    return "\n".join(indent + "  ".join(f"{v:12.5g}" for v in row) for row in m)


def cmd_design(args: argparse.Namespace) -> int:
    """``hil design``."""
    from hil.control.design import design_report
    from hil.control.model import tf_coefficients, transfer_functions

    p = _load_params(args)
    d = _make_design(args, p)
    rep = design_report(d)
    tfs = {k: tf_coefficients(v) for k, v in transfer_functions(d.model).items()}
    rep["transfer_functions"] = tfs
    rep["params"] = p.name
    if args.json:
        print(json.dumps(rep, indent=2))
        return EXIT_OK
    print(f"design for {p.name}: {rep['input']} input [{rep['input_unit']}], {rep['rate_hz']:g} Hz")
    print(f"states: {', '.join(rep['states'])}; outputs: {', '.join(rep['outputs'])}")
    print("A =\n" + _fmt_matrix(d.model.A))
    print("B =\n" + _fmt_matrix(d.model.B))
    print("C =\n" + _fmt_matrix(d.model.C))
    print(f"Q = diag({', '.join(f'{v:g}' for v in rep['Q'])}), R = {rep['R']:g}")
    print("K (continuous lqr)  = [" + "  ".join(f"{v:.4f}" for v in rep["K_continuous"]) + "]")
    print("K (discrete dlqr)   = [" + "  ".join(f"{v:.4f}" for v in rep["K_discrete"]) + "]")
    print("closed-loop poles (continuous): " + ", ".join(f"{re:.3f}{im:+.3f}j" for re, im in rep["poles_continuous"]))
    print("closed-loop poles (discrete):   " + ", ".join(f"{re:.5f}{im:+.5f}j" for re, im in rep["poles_discrete"]))
    print("Kalman gain (measurement update, columns theta, x) =\n" + _fmt_matrix(d.K_f))
    for name, tf in tfs.items():
        num = ", ".join(f"{c:.5g}" for c in tf["num"])
        den = ", ".join(f"{c:.5g}" for c in tf["den"])
        print(f"{name}: num [{num}]  den [{den}]")
    return EXIT_OK


def _install_stop_signals(stop: Callable[[str], None]) -> None:
    for sig in (signal.SIGINT, signal.SIGTERM):
        signal.signal(sig, lambda signum, frame: stop(signal.Signals(signum).name))


def _print_summary(summary: dict[str, Any], as_json: bool) -> None:
    if as_json:
        print(json.dumps(summary, indent=2, default=str))
        return
    keys = ("balanced", "final_mode", "reason", "settle_time_s", "max_abs_theta_rad", "max_abs_x_m",
            "final_theta_rad", "final_x_m", "max_abs_voltage_v", "cycles", "deadline_misses", "sim_seconds",
            "wall_seconds", "realtime_factor")
    for k in keys:
        if k in summary:
            v = summary[k]
            print(f"{k:22s} {v:.6g}" if isinstance(v, float) else f"{k:22s} {v}")
    c = summary.get("compute_us")
    if c:
        print(f"{'compute_us':22s} p50 {c['p50']:.1f}  p99 {c['p99']:.1f}  max {c['max']:.1f}")
    if summary.get("estimate_rms_error"):
        errs = "  ".join(f"{k} {v:.3g}" for k, v in summary["estimate_rms_error"].items())
        print(f"{'estimate_rms_error':22s} {errs}")


def cmd_sim(args: argparse.Namespace) -> int:
    """``hil sim``."""
    from hil.app.sim import SimConfig, run_sim

    p = _load_params(args)
    d = _make_design(args, p, "voltage")
    rate = 1.0 / d.dt
    stop_reason: list[str] = []
    _install_stop_signals(stop_reason.append)
    cfg = SimConfig(duration=args.duration, theta0=args.theta0, x0=args.x0, rate=rate, lockstep=args.lockstep,
                    seed=args.seed, disturbance=args.disturbance, trace=args.trace, faults=faults_from_args(args),
                    hold=args.hold, recover=args.recover)
    result = run_sim(p, d, cfg, should_stop=lambda: bool(stop_reason))
    if stop_reason:
        result.summary["interrupted_by"] = stop_reason[0]
    if args.telemetry:
        result.node.telemetry.write_csv(args.telemetry)
    if args.plot:
        from hil.app.plot import plot_run

        plot_run(result.node.telemetry.array(), args.plot, title=f"hil sim: {p.name}, {rate:g} Hz")
    _print_summary(result.summary, args.json)
    if stop_reason:
        return EXIT_OK
    return EXIT_OK if result.summary["balanced"] else EXIT_NOT_BALANCED


def cmd_run(args: argparse.Namespace) -> int:
    """``hil run``."""
    from hil.app.run import run_controller

    p = _load_params(args)
    d = _make_design(args, p, "voltage")
    stop_reason: list[str] = []
    _install_stop_signals(stop_reason.append)
    summary, node = run_controller(p, d, args, should_stop=lambda: bool(stop_reason))
    if stop_reason:
        summary["interrupted_by"] = stop_reason[0]
    if args.telemetry:
        node.telemetry.write_csv(args.telemetry)
    if args.plot:
        from hil.app.plot import plot_run

        plot_run(node.telemetry.array(), args.plot, title=f"hil run: {p.name}")
    _print_summary(summary, args.json)
    if stop_reason and summary["final_mode"] != "fault":
        return EXIT_OK
    return EXIT_OK if summary["balanced"] else EXIT_NOT_BALANCED


def cmd_plot(args: argparse.Namespace) -> int:
    """``hil plot``."""
    from hil.app.plot import plot_run
    from hil.node.telemetry import read_csv

    try:
        data = read_csv(args.telemetry)
    except (OSError, ValueError, StopIteration) as err:
        raise HilError(f"cannot read telemetry {args.telemetry}: {err}") from err
    plot_run(data, args.output, title=args.telemetry)
    return EXIT_OK


def cmd_faults(args: argparse.Namespace) -> int:
    """``hil faults``: exit 0 when every scenario ended as a safe rig must, 1 otherwise."""
    from hil.control.design import make_design
    from hil.suites.faults import markdown, run_all

    p = _load_params(args)
    rows = run_all(p, make_design(p, kind="voltage"), seed=args.seed)
    print(json.dumps(rows, indent=2, default=str) if args.json else markdown(rows))
    return EXIT_OK if all(r["ok"] and r["records_complete"] for r in rows) else EXIT_NOT_BALANCED


def cmd_bench(args: argparse.Namespace) -> int:
    """``hil bench`` (see :mod:`hil.suites.bench.command`)."""
    from hil.suites.bench.command import cmd_bench as run_bench

    return run_bench(args)


def cmd_check(args: argparse.Namespace) -> int:
    """``hil check``: exit 0 when the rig looks right, 1 when it does not."""
    from hil.app.check import format_report, run_check

    report = run_check(_load_params(args), args)
    print(json.dumps(report, indent=2, default=str) if args.json else format_report(report))
    return EXIT_OK if report["ok"] else EXIT_NOT_BALANCED


COMMANDS = {"check": cmd_check, "design": cmd_design, "sim": cmd_sim, "run": cmd_run, "plot": cmd_plot,
            "faults": cmd_faults, "bench": cmd_bench}


def main(argv: Sequence[str] | None = None) -> int:
    """Entry point of ``hil``."""
    args = build_parser().parse_args(argv)
    try:
        return COMMANDS[args.command](args)
    except HilError as err:
        print(f"hil {args.command}: error: {err}", file=sys.stderr)
        return EXIT_USAGE


if __name__ == "__main__":  # pragma: no cover
    sys.exit(main())
