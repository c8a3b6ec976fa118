"""``hil bench``: the latency/jitter suite (:mod:`hil.suites.bench`). Exit codes: 0 all cases met the
thresholds, 1 one did not (or a case failed to run), 2 usage errors (including a tuning option the OS does
not permit). SIGINT/SIGTERM end the running case with all it started (by its process group's PID) and print
the cases that finished, marked partial: exit 0."""

from __future__ import annotations

import argparse
import sys
from collections.abc import Sequence
from typing import Any

from hil.cli.args import (
    EXIT_NOT_BALANCED,
    EXIT_OK,
    EXIT_USAGE,
    add_bus_arguments,
    add_params_arguments,
    add_tuning_arguments,
    check_loop_rate,
    check_run_outputs,
    dumps_json,
    positive,
)
from hil.cli.args import tuning_from_args as run_tuning_from_args
from hil.cli.progress import Progress, add_progress_arguments, progress_wanted
from hil.cli.signals import Interrupted, stop_signals
from hil.suites.bench.suite import SCENARIOS, SETUPS, case_seconds, run_case_child, sweep_summary, tuning_variants

EXIT_FAILED = EXIT_NOT_BALANCED
CASE_OVERHEAD_S = 3.0  # a case's start-up and analysis beyond its loop [s], for the time-left estimate


def _rates(text: str) -> list[float]:
    try:
        out = [float(v) for v in text.replace(",", " ").split()]
    except ValueError:
        raise argparse.ArgumentTypeError(f"expected rates like 200,500,1000, got {text!r}") from None
    if not out or any(not r > 0 for r in out):
        raise argparse.ArgumentTypeError(f"expected positive rates, got {text!r}")
    return sorted(out)


def _choices(allowed: Sequence[str]) -> Any:
    def parse(text: str) -> list[str]:
        items = [v.strip() for v in text.split(",") if v.strip()]
        bad = [v for v in items if v not in allowed]
        if bad or not items:
            raise argparse.ArgumentTypeError(f"expected a comma list of {', '.join(allowed)}, got {text!r}")
        return items
    return parse


def register(subparsers: Any) -> argparse.ArgumentParser:
    """Add ``bench`` to ``hil``'s subparsers."""
    b = subparsers.add_parser("bench", help="latency/jitter suite: the real loop against the rig, with the OS floor",
                              description="The latency/jitter suite: the real controller loop against the rig, "
                                          "measured beside cyclictest.")
    add_params_arguments(b)
    add_bus_arguments(b)
    b.add_argument("--rate", type=positive, default=1000.0, help="loop rate [Hz] (default 1000)")
    g = b.add_mutually_exclusive_group()
    g.add_argument("--duration", type=positive, default=None, help="seconds per case (default 10)")
    g.add_argument("--cycles", type=int, default=None, help="cycles per case")
    b.add_argument("--scenario", type=_choices(SCENARIOS), default=["idle"],
                   help="comma list of idle, cpu (load on the other cores), bus (background sender), cpu+bus")
    b.add_argument("--setup", type=_choices(SETUPS), default=["inproc"],
                   help="comma list of inproc (rig in a thread) and twoproc (firmware-sim in its own process; "
                        "default bus: udp_multicast inside a private network namespace)")
    b.add_argument("--bus-load", type=float, default=50.0, metavar="PCT", help="bus load share of the bitrate [%%]")
    b.add_argument("--line-bitrate", type=float, default=1e6, help="bitrate the load and the sweep refer to [bit/s]")
    b.add_argument("--stall-ms", type=float, default=10.0, help="a gap over this is a stall episode [ms]")
    t = add_tuning_arguments(b)  # hil run's options, and the bench's own below
    t.add_argument("--gc-freeze", action=argparse.BooleanOptionalAction, default=None, help="freeze the gc")
    t.add_argument("--prealloc", action=argparse.BooleanOptionalAction, default=None,
                   help="preallocate the loop's records")
    t.add_argument("--openblas1", action="store_true", help="run with OPENBLAS_NUM_THREADS=1")
    t.add_argument("--compare-tuning", action="store_true",
                   help="measure every option on and off: none, each alone, all, all but each")
    b.add_argument("--sweep", type=_rates, default=None, metavar="R1,R2,...",
                   help="rates [Hz]: the highest that holds the thresholds, and the bus load each needs")
    b.add_argument("--max-p99-us", type=float, default=None, help="fail when period error p99 exceeds this [us]")
    b.add_argument("--max-miss-rate", type=float, default=None, help="fail when the deadline miss rate exceeds this")
    b.add_argument("--max-latency-p99-us", type=float, default=None,
                   help="fail when sensor-to-command latency p99 exceeds this [us]")
    b.add_argument("--no-cyclictest", action="store_true", help="do not run cyclictest beside the loop")
    b.add_argument("--json", action="store_true", help="print the results as JSON")
    b.add_argument("--plot", metavar="FILE.png", help="histograms and period error over time")
    add_progress_arguments(b)
    b.set_defaults(func=cmd_bench)
    return b


def tuning_from_args(args: argparse.Namespace) -> dict[str, Any]:
    """The tuning dict a bench case carries: ``hil run``'s reading of the same options, as a dict."""
    return run_tuning_from_args(args).as_dict()


def build_cases(args: argparse.Namespace) -> list[dict[str, Any]]:
    """Every case the options ask for, in run order."""
    from hil.suites.bench.case import default_case
    from hil.suites.bench.report import tuning_label

    base = default_case()
    base.update({
        "duration": args.duration or 10.0, "cycles": args.cycles, "bus_load_pct": args.bus_load,
        "bitrate": args.line_bitrate, "lead_us": args.lead_us, "stall_gap": args.stall_ms * 1e-3,
        "cyclictest": not args.no_cyclictest, "interface": args.interface, "channel": args.channel,
        "params": args.params, "overrides": list(args.overrides), "openblas1": args.openblas1,
    })
    tunings = tuning_variants(tuning_from_args(args)) if args.compare_tuning else [(tuning_from_args(args),
                                                                                   args.openblas1)]
    rates = args.sweep or [args.rate]
    cases = []
    for rate in rates:
        for setup in args.setup:
            for scenario in args.scenario:
                for tuning, blas in tunings:
                    label = f"{setup} {scenario} {rate:g}Hz {tuning_label(tuning, blas)}"
                    cases.append({**base, "rate": rate, "setup": setup, "scenario": scenario, "tuning": tuning,
                                  "openblas1": blas, "label": label})
    return cases


def cmd_bench(args: argparse.Namespace) -> int:
    """``hil bench``: run the cases, report, and apply the thresholds."""
    from hil.suites.bench.report import requirement_checks

    if args.cycles is not None and args.cycles < 10:
        print("hil bench: error: --cycles must be at least 10", file=sys.stderr)
        return EXIT_USAGE
    check_run_outputs(args)
    if not args.sweep:
        check_loop_rate(args.rate, "--rate")
    cases = build_cases(args)
    results: list[dict[str, Any]] = []
    with stop_signals() as flag:
        try:
            with Progress("hil bench", len(cases), enabled=progress_wanted(args),
                          expected_s=sum(case_seconds(c) + CASE_OVERHEAD_S for c in cases)) as progress:
                for case in cases:
                    progress.step(case["label"])
                    r = run_case_child(case, hold=flag.held)
                    if r.get("usage"):
                        print(f"hil bench: error: {r['error']}", file=sys.stderr)
                        return EXIT_USAGE
                    if "error" not in r:
                        r["requirements"] = requirement_checks(r)
                    results.append(r)
        except Interrupted:
            pass
        flag.finish()  # from here on a signal only lets the report complete
        return _report(args, cases, results, flag.name)


def _report(args: argparse.Namespace, cases: list[dict[str, Any]], results: list[dict[str, Any]],
            stopped_by: str | None) -> int:
    """Print the cases that ran (``stopped_by``: the signal that ended the run early) and apply the thresholds."""
    from hil.suites.bench.report import plot, table
    from hil.suites.bench.stats import check_thresholds

    thresholds = {"max_p99_us": args.max_p99_us, "max_miss_rate": args.max_miss_rate,
                  "max_latency_p99_us": args.max_latency_p99_us}
    failed = [r for r in results if "error" in r]
    for r in results:
        if "error" not in r:
            r["threshold_failures"] = check_thresholds(r, **thresholds)
            if r["threshold_failures"]:
                failed.append(r)
    not_run = [c["label"] for c in cases[len(results):]]
    report: dict[str, Any] = {"cases": results, "partial": stopped_by is not None, "interrupted_by": stopped_by,
                              "not_run": not_run}
    if args.sweep:
        sweep_thr = {k: v for k, v in thresholds.items()}
        if all(v is None for v in sweep_thr.values()):
            sweep_thr = {"max_p99_us": None, "max_miss_rate": 1e-3, "max_latency_p99_us": None}
        report["sweep"] = sweep_summary(results, sweep_thr, bitrate=args.line_bitrate)
    if args.plot and results:
        plot(results, args.plot)
    if args.json:
        print(dumps_json(report, indent=1))
    else:
        print(table(results))
        for r in results:
            for note in r.get("notes", []):
                print(f"note ({r['label']}): {note}")
            if r.get("cyclictest", {}).get("available") is False:
                print(f"note ({r['label']}): no cyclictest figures (not installed or not run)")
            for f in r.get("threshold_failures", []):
                print(f"FAIL ({r['label']}): {f}")
            if "error" in r:
                print(f"FAIL ({r['label']}): {r['error']}")
        if "sweep" in report:
            s = report["sweep"]
            for row in s["rates"]:
                print(f"sweep {row['rate_hz']:7g} Hz: {'holds' if row['holds'] else 'fails'}; needs "
                      f"{row['bus_load_needed'] * 100:5.1f} % of the bus" + (f" ({'; '.join(row['fails'])})"
                                                                           if row["fails"] else ""))
            print(f"sweep: highest sustainable rate {s['highest_sustainable_hz']} Hz; bus limit "
                  f"{s['bus_limit_hz']:.0f} Hz with the periodic frames ({s['bus_limit_hz_two_frames_only']:.0f} Hz "
                  "for the two per-cycle frames alone)")
        if stopped_by:
            print(f"partial: stopped by {stopped_by} after {len(results)} of {len(cases)} cases; not run: "
                  f"{', '.join(not_run)}")
    if stopped_by:
        return EXIT_OK
    if args.sweep:
        return EXIT_OK if report["sweep"]["highest_sustainable_hz"] is not None else EXIT_FAILED
    return EXIT_FAILED if failed else EXIT_OK
