"""``hil identify``: experiments on the rig (the pendulum hanging), a grey-box fit, a parameter file.

Three sources, exactly one: ``--sim-params TRUE`` (an in-process simulated rig in lock-step, built from
parameters the identifier does not see), ``-i IFACE -c CHANNEL`` (any rig on a bus, in real time), or
``--from FILE...`` (recorded CAN traces of earlier experiments). Exit codes: 0 identified (or Ctrl-C: safe
stop, nothing written), 1 the experiments stopped on a limit, 2 usage, files or records that cannot be used.
"""

from __future__ import annotations

import argparse
import sys
from pathlib import Path
from typing import Any

from hil.cli.args import (
    EXIT_NOT_BALANCED,
    EXIT_OK,
    add_bus_arguments,
    add_params_arguments,
    bus_options_from_args,
    check_output_path,
    dumps_json,
    install_stop_signals,
    number_in,
    params_from_args,
    plot_suffixes,
    positive,
    trace_suffixes,
)
from hil.errors import HilError
from hil.ident.experiments import DECAY_S


def register(sub: Any) -> argparse.ArgumentParser:
    """Add ``identify`` to ``hil``'s subparsers."""
    s = sub.add_parser("identify", help="identify the rig's parameters from experiments (pendulum hanging)")
    add_params_arguments(s, help_text="START parameters (calibration, m, l, drive; the first guess)")
    s.add_argument("-o", "--output", metavar="FILE.toml", help="the identified parameter file (for --params)")
    src = s.add_argument_group("source (exactly one)")
    src.add_argument("--sim-params", metavar="PRESET|FILE",
                     help="experiments on an in-process simulated rig with these (hidden) parameters, lock-step")
    src.add_argument("--sim-set", action="append", default=[], metavar="SECTION.KEY=VALUE",
                     help="override one parameter of the simulated rig (repeatable)")
    src.add_argument("--from", dest="from_files", nargs="+", metavar="FILE",
                     help="fit recorded CAN traces (any python-can LogReader format) of earlier experiments")
    add_bus_arguments(s)
    s.add_argument("--compare", metavar="PRESET|FILE",
                   help="report each value's error against these parameters (default with --sim-params: its truth)")
    s.add_argument("--rate", type=number_in(100.0, 3700.0, " Hz"), default=1000.0, help="command rate [Hz]")
    s.add_argument("--v-max", type=positive, default=5.0, help="largest voltage of any experiment [V] (default 5)")
    s.add_argument("--x-max", type=positive, default=None,
                   help="soft travel limit [m] (default: the smaller of 0.25 and limits.x_max)")
    s.add_argument("--t-max", type=positive, default=60.0, help="time limit of the experiments [s] (default 60)")
    s.add_argument("--decay", type=number_in(3.0, 60.0, " s"), default=DECAY_S,
                   help=f"free decay to record [s] (default {DECAY_S:g}: the pivot's viscous and dry friction apart)")
    s.add_argument("--amplitudes", type=_amplitudes, default=(1.5, 3.0, 4.5), metavar="V,V,...",
                   help="voltage step amplitudes, each run both ways (default 1.5,3,4.5; at most --v-max)")
    s.add_argument("--trace", metavar="FILE", help="write the experiments' frames (.log, .blf, ...; --from reads it)")
    s.add_argument("--json", action="store_true", help="print the summary as JSON")
    s.add_argument("--plot", metavar="FILE.png", help="plot the held-out data against the identified model")
    s.add_argument("--quiet", action="store_true", help="no progress on stderr")
    s.set_defaults(func=cmd_identify)
    return s


def _amplitudes(text: str) -> tuple[float, ...]:
    try:
        values = tuple(float(v) for v in text.replace(",", " ").split())
    except ValueError:
        raise argparse.ArgumentTypeError(f"expected voltages separated by commas, got {text!r}") from None
    if not values or not all(0 < v < 1e3 for v in values):
        raise argparse.ArgumentTypeError(f"expected positive voltages, got {text!r}")
    return values


def _check(args: argparse.Namespace) -> None:
    sources = [args.sim_params is not None, args.interface is not None or args.channel is not None,
               args.from_files is not None]
    if sum(sources) != 1:
        raise HilError("give exactly one source: --sim-params TRUE, -i IFACE -c CHANNEL, or --from FILE...")
    if args.sim_set and args.sim_params is None:
        raise HilError("--sim-set needs --sim-params")
    if args.from_files is not None and args.trace:
        raise HilError("--trace records experiments; with --from there are none")
    if args.output is None and not args.json:
        raise HilError("nothing to write: give -o FILE.toml (and/or --json)")
    if args.output is not None:
        check_output_path("--output", args.output, {".toml"})
    if args.plot:
        check_output_path("--plot", args.plot, plot_suffixes())
    if args.trace:
        check_output_path("--trace", args.trace, trace_suffixes(), gzip_ok=True)


def _write_trace(path: str, messages: list) -> None:
    import can

    with can.Logger(path) as logger:
        for m in messages:
            logger.on_message_received(m)


def cmd_identify(args: argparse.Namespace) -> int:
    """``hil identify``."""
    from hil import params as params_mod
    from hil.ident import fit as fit_mod
    from hil.ident import report
    from hil.ident.experiments import Safety, plan
    from hil.ident.record import check_usable, read_traces

    _check(args)
    stop = install_stop_signals()  # from here on SIGINT/SIGTERM end the experiments or the fit cleanly
    start = params_from_args(args)
    truth = params_mod.load(args.sim_params, args.sim_set) if args.sim_params is not None else None
    compare = params_mod.load(args.compare) if args.compare is not None else truth
    extra: dict[str, Any] = {}
    if args.from_files is not None:
        record = read_traces(args.from_files)
        source = "--from " + " ".join(args.from_files)
    else:
        from hil.ident.session import Progress, run_lockstep, run_on_bus

        limits: dict[str, float] = {"v_max": args.v_max, "t_max": args.t_max}
        if args.x_max is not None:
            if args.x_max >= start.track.length / 2:
                raise HilError(f"--x-max {args.x_max:g} m is not inside the end stops (+-{start.track.length / 2:g} m)")
            limits["x_max"] = args.x_max
        safety = Safety.from_params(start, **limits)
        segments = plan(start, safety, decay=args.decay, amplitudes=args.amplitudes)
        progress = Progress(sys.stderr, enabled=False if args.quiet else None)
        if truth is not None:
            session = run_lockstep(truth, start, safety, rate=args.rate, should_stop=lambda: bool(stop),
                                   progress=progress, segments=segments)
            source = f"--sim-params {args.sim_params}"
        else:
            session = run_on_bus(start, safety, bus_options_from_args(args), rate=args.rate,
                                 should_stop=lambda: bool(stop), progress=progress, segments=segments)
            source = f"{args.interface}:{args.channel}"
        if args.trace:
            _write_trace(args.trace, session.messages)
        exp = session.experiments
        extra["experiments"] = {"ended": exp.reason, "rig_seconds": session.rig_seconds,
                                "wall_seconds": session.wall_seconds, "max_abs_x_m": exp.max_abs_x,
                                "max_abs_voltage_v": exp.max_abs_v, "max_swing_rad": exp.max_swing,
                                "phases": [(round(t, 3), ph) for t, ph in exp.log]}
        if exp.reason != "complete":
            stopped = {"stopped": exp.reason, **extra}
            print(dumps_json(stopped) if args.json else f"hil identify: stopped at 0 V, disabled: {exp.reason}",
                  file=sys.stdout if args.json else sys.stderr)
            return EXIT_OK if exp.reason == "interrupted" else EXIT_NOT_BALANCED
        record = check_usable(session.record, source)
    import time

    t0 = time.perf_counter()
    try:
        fit, windows = fit_mod.identify(record, start, should_stop=lambda: bool(stop))
    except fit_mod.FitInterruptedError:
        print(f"hil identify: interrupted by {stop[0]} during the fit; nothing written (experiments, if any, "
              "had ended at 0 V, disabled)", file=sys.stderr)
        return EXIT_OK
    identified = fit_mod.to_params(start, fit.values)
    validation = fit_mod.validate(identified, windows)
    extra["fit_run"] = {"wall_seconds": time.perf_counter() - t0, "model_evaluations": fit.evaluations,
                    "windows": len(windows), "record_seconds": record.duration}
    out = report.summary(fit, start, validation, truth=compare, **extra)
    if args.output is not None:
        text = report.toml_text(args.params, start, fit, source=source, overrides=args.overrides)
        Path(args.output).write_text(text, encoding="utf-8")
        params_mod.load(args.output)  # what was written loads: --params takes it
        out["output"] = args.output
    if args.plot:
        report.plot(validation, args.plot, title=f"hil identify: {source}, held-out data")
    if args.json:
        print(dumps_json(out))
    else:
        for k, v in out["identified"].items():
            err = out.get("recovery_error_pct", {}).get(k)
            tail = f"   ({err:+.2f} % from the truth)" if err is not None else ""
            print(f"{k:16s} {v['value']:11.6g} +- {v['ci95']:.2g} {v['unit']}{tail}")
        val = out["validation"]
        if val.get("windows"):
            print(f"validation (held out): x rms {val['x_rms_m'] * 1e3:.3f} mm, max {val['x_max_m'] * 1e3:.3f} mm; "
                  f"theta rms {val['theta_rms_rad'] * 1e3:.2f} mrad, max {val['theta_max_rad'] * 1e3:.2f} mrad")
        if args.output:
            print(f"wrote {args.output}")
    return EXIT_OK
