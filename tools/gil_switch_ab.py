#!/usr/bin/env python3
"""A/B of the GIL hand-off interval for the in-process real-time run (``hil sim`` without ``--lockstep``).

    python3 tools/gil_switch_ab.py [--pairs 5] [--duration 10] [--intervals-us 5000,200] [--rate 1000]

Runs ``hil.app.sim.run_sim`` in real time, the intervals interleaved (one run of each per pair, so both see the
same hour of this shared machine), and prints JSON: per interval, how many runs ended balanced, their
deadline misses and host stalls, and each run's stop reason. The interval under test is the run's
``SimConfig.switch_interval`` (default ``hil.app.sim.RIG_THREAD_SWITCH_INTERVAL_S``); 5000 us is CPython's.
"""

from __future__ import annotations

import argparse
import json
import sys
from pathlib import Path

sys.path.insert(0, str(Path(__file__).resolve().parent.parent))

import hil.app.sim as sim
from hil import params
from hil.control.design import make_design


def main(argv: list[str] | None = None) -> int:
    ap = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    ap.add_argument("--pairs", type=int, default=5, help="runs of each interval (default 5)")
    ap.add_argument("--duration", type=float, default=10.0, help="seconds per run (default 10)")
    ap.add_argument("--intervals-us", default="5000,200", help="comma list of intervals [us] (default 5000,200)")
    ap.add_argument("--rate", type=float, default=1000.0, help="loop rate [Hz] (default 1000)")
    args = ap.parse_args(argv)
    intervals = [float(v) * 1e-6 for v in args.intervals_us.split(",")]
    p = params.load("default")
    design = make_design(p, rate=args.rate)
    runs: dict[float, list[dict]] = {i: [] for i in intervals}
    for _ in range(args.pairs):
        for interval in intervals:
            cfg = sim.SimConfig(duration=args.duration, rate=args.rate, lockstep=False, switch_interval=interval)
            s = sim.run_sim(p, design, cfg).summary
            runs[interval].append({"balanced": s["balanced"], "reason": s["reason"],
                                   "deadline_misses": s["deadline_misses"], "host_stalls": s["host_stalls"]["count"]})
            print(f"{interval * 1e6:g} us: {runs[interval][-1]}", file=sys.stderr, flush=True)
    out = {f"{i * 1e6:g}us": {"balanced": f"{sum(r['balanced'] for r in rs)}/{len(rs)}",
                              "deadline_misses": [r["deadline_misses"] for r in rs],
                              "host_stalls": [r["host_stalls"] for r in rs],
                              "reasons": [r["reason"] for r in rs]} for i, rs in runs.items()}
    print(json.dumps(out, indent=2))
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
