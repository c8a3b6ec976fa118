"""``hil bench``: the latency/jitter suite. Runs the real controller loop against the rig and measures it.

Each case (setup × scenario × tuning × rate) runs in a fresh child process (:mod:`hil.suites.bench.case`) with
cyclictest beside it at the same interval; the figures are made by :mod:`hil.suites.bench.report` from
:mod:`hil.suites.bench.stats`. Exit codes: 0 all cases met the thresholds, 1 one did not (or a case failed to
run), 2 usage errors (including a tuning option the OS does not permit).

``add_bench_parser(subparsers)`` registers the subcommand on ``hil``'s parser; ``cmd_bench(args)`` runs it;
``main(argv)`` runs it on its own (``python -m hil.suites.bench.command ...``).
"""

from __future__ import annotations

import argparse
import json
import os
import shutil
import subprocess
import sys
from collections.abc import Sequence
from typing import Any

from hil.suites.bench.stats import check_thresholds
from hil.timing import BEST_TUNING, Tuning

EXIT_OK, EXIT_FAILED, EXIT_USAGE = 0, 1, 2
SCENARIOS = ("idle", "cpu", "bus", "cpu+bus")
SETUPS = ("inproc", "twoproc")

# The default is hil run's (hil.timing.BEST_TUNING, docs/timing.md); --no-tuning starts from every option off.
DEFAULT_TUNING: dict[str, Any] = BEST_TUNING.as_dict()
NO_TUNING: dict[str, Any] = Tuning().as_dict()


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


def add_bench_parser(subparsers: Any) -> argparse.ArgumentParser:
    """Register ``bench`` on ``hil``'s subparsers (created with ``parser_class=hil.cli.main._Parser``)."""
    from hil.transport.frame_io import add_bus_arguments
    from hil.cli.main import _add_params_args, _positive, add_tuning_arguments

    b = subparsers.add_parser("bench", help="latency/jitter suite: the real loop against the rig, with the OS floor",
                              description=__doc__.split("\n\n")[0])
    _add_params_args(b)
    add_bus_arguments(b)
    b.add_argument("--rate", type=_positive, default=1000.0, help="loop rate [Hz] (default 1000)")
    g = b.add_mutually_exclusive_group()
    g.add_argument("--duration", type=_positive, default=None, help="seconds per case (default 10)")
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
    b.set_defaults(func=cmd_bench)
    return b


def tuning_from_args(args: argparse.Namespace) -> dict[str, Any]:
    """The tuning dict a bench case carries: ``hil run``'s reading of the same options, as a dict."""
    from hil.cli.main import tuning_from_args as run_tuning

    return run_tuning(args).as_dict()


def tuning_variants(best: dict[str, Any], *, fifo: int = 80, cpu: int | None = None) -> list[tuple[dict, bool]]:
    """(tuning, openblas1) pairs that measure each option on and off: none, each alone, all, all but each."""
    cpu = cpu if cpu is not None else max(os.sched_getaffinity(0))
    full = {**best, "spin": best["spin"] or 200e-6, "timer_slack_ns": best["timer_slack_ns"] or 1,
            "fifo_priority": best["fifo_priority"] or fifo, "cpus": best["cpus"] or [cpu], "gc_freeze": True,
            "prealloc": True}
    out: list[tuple[dict, bool]] = [(dict(NO_TUNING), False)]
    for key in ("spin", "timer_slack_ns", "fifo_priority", "cpus", "gc_freeze", "prealloc"):
        out.append(({**NO_TUNING, key: full[key]}, False))
    out.append((dict(NO_TUNING), True))
    out.append((dict(full), True))
    for key in ("spin", "timer_slack_ns", "fifo_priority", "cpus", "gc_freeze", "prealloc"):
        out.append(({**full, key: NO_TUNING[key]}, True))
    out.append((dict(full), False))
    return out


def build_cases(args: argparse.Namespace) -> list[dict[str, Any]]:
    """Every case the options ask for, in run order."""
    from hil.suites.bench.report import tuning_label
    from hil.suites.bench.case import default_case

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


def _case_command(case: dict[str, Any]) -> list[str]:
    cmd = [sys.executable, "-m", "hil.suites.bench.case", json.dumps(case)]
    if case["setup"] == "twoproc" and (case["interface"] or "udp_multicast") == "udp_multicast":
        from hil.suites.bench.case import _isolated_netns

        if not _isolated_netns()[0]:
            unshare = shutil.which("unshare")
            if unshare is None or os.geteuid() != 0:
                raise PermissionError("twoproc on udp_multicast needs a private network namespace: run as root "
                                      "(unshare -n), or give a bus with -i/-c (e.g. socketcan vcan0)")
            cmd = [unshare, "-n", "--", *cmd]
    return cmd


def run_case_child(case: dict[str, Any], timeout_pad: float = 60.0) -> dict[str, Any]:
    """Run one case in a fresh child process; its figures, or ``{"error": ...}``."""
    env = dict(os.environ)
    if case["openblas1"]:
        env["OPENBLAS_NUM_THREADS"] = "1"
    else:
        env.pop("OPENBLAS_NUM_THREADS", None)
    repo = os.path.dirname(os.path.dirname(os.path.abspath(__file__)))
    env["PYTHONPATH"] = repo + os.pathsep + env.get("PYTHONPATH", "")
    duration = case["cycles"] / case["rate"] if case["cycles"] else case["duration"]
    try:
        proc = subprocess.run(_case_command(case), capture_output=True, text=True, env=env,
                              timeout=duration + timeout_pad)
    except PermissionError as err:
        return {"label": case["label"], "rate_hz": case["rate"], "error": str(err), "usage": True}
    except subprocess.TimeoutExpired:
        return {"label": case["label"], "rate_hz": case["rate"], "error": "case timed out"}
    lines = [ln for ln in proc.stdout.splitlines() if ln.startswith("{")]
    if not lines:
        return {"label": case["label"], "rate_hz": case["rate"],
                "error": f"no result (exit {proc.returncode}): {proc.stderr.strip()[-500:]}"}
    out = json.loads(lines[-1])
    out.setdefault("label", case["label"])
    out.setdefault("rate_hz", case["rate"])
    if "error" in out and out["error"].startswith("tuning:"):
        out["usage"] = True
    return out


def sweep_summary(results: list[dict[str, Any]], thresholds: dict[str, float | None], *,
                  bitrate: float = 1e6) -> dict[str, Any]:
    """Per rate: whether every case holds ``thresholds``, the bus load the rate needs; the highest rate that holds."""
    from hil.suites.bench.load import background_bits_per_s, bus_load_for_rate, max_rate_for_bus
    from hil.protocol import default_codec

    bg = background_bits_per_s(default_codec())
    rows = []
    for rate in sorted({r["rate_hz"] for r in results if "rate_hz" in r}):
        at = [r for r in results if r.get("rate_hz") == rate]
        # a case that did not run does not hold: it fails with its error
        fails = [f for r in at for f in ([f"case failed: {r['error']}"] if "error" in r else
                                         check_thresholds(r, **thresholds))]
        rows.append({"rate_hz": rate, "holds": not fails, "fails": fails,
                     "bus_load_needed": bus_load_for_rate(rate, bitrate=bitrate, background_bits_per_s=bg)})
    holding = [r["rate_hz"] for r in rows if r["holds"]]
    return {"rates": rows, "highest_sustainable_hz": max(holding) if holding else None,
            "thresholds": thresholds,
            "bus_limit_hz": max_rate_for_bus(bitrate=bitrate, background_bits_per_s=bg),
            "bus_limit_hz_two_frames_only": max_rate_for_bus(bitrate=bitrate)}


def cmd_bench(args: argparse.Namespace) -> int:
    """``hil bench``: run the cases, report, and apply the thresholds."""
    from hil.suites.bench.report import plot, requirement_checks, table

    if args.cycles is not None and args.cycles < 10:
        print("hil bench: error: --cycles must be at least 10", file=sys.stderr)
        return EXIT_USAGE
    cases = build_cases(args)
    results = []
    for case in cases:
        if not args.json:
            print(f"running {case['label']} ...", file=sys.stderr, flush=True)
        r = run_case_child(case)
        if r.get("usage"):
            print(f"hil bench: error: {r['error']}", file=sys.stderr)
            return EXIT_USAGE
        if "error" not in r:
            r["requirements"] = requirement_checks(r)
        results.append(r)
    thresholds = {"max_p99_us": args.max_p99_us, "max_miss_rate": args.max_miss_rate,
                  "max_latency_p99_us": args.max_latency_p99_us}
    failed = [r for r in results if "error" in r]
    for r in results:
        if "error" not in r:
            r["threshold_failures"] = check_thresholds(r, **thresholds)
            if r["threshold_failures"]:
                failed.append(r)
    report: dict[str, Any] = {"cases": results}
    if args.sweep:
        sweep_thr = {k: v for k, v in thresholds.items()}
        if all(v is None for v in sweep_thr.values()):
            sweep_thr = {"max_p99_us": None, "max_miss_rate": 1e-3, "max_latency_p99_us": None}
        report["sweep"] = sweep_summary(results, sweep_thr, bitrate=args.line_bitrate)
    if args.plot:
        plot(results, args.plot)
    if args.json:
        print(json.dumps(report, indent=1, default=float))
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
    if args.sweep:
        return EXIT_OK if report["sweep"]["highest_sustainable_hz"] is not None else EXIT_FAILED
    return EXIT_FAILED if failed else EXIT_OK


def main(argv: Sequence[str] | None = None) -> int:
    """``python -m hil.suites.bench.command ...``: ``hil bench ...`` (the same parser, errors and exit codes)."""
    from hil.cli.main import main as hil_main

    argv = list(sys.argv[1:] if argv is None else argv)
    if not argv or argv[0] != "bench":
        argv = ["bench", *argv]
    return hil_main(argv)


if __name__ == "__main__":  # pragma: no cover
    sys.exit(main())
