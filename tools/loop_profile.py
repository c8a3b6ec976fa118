#!/usr/bin/env python3
"""Where a lock-step millisecond goes: the loop's wall time per simulated ms, split by stage (JSON out).

    python3 tools/loop_profile.py [--duration 10] [--rate 1000] [--ideal-timing] [--top 25]

Runs ``hil sim``'s lock-step loop (the default rig and design) twice in this process: once plainly, for the
wall time per simulated ms, and once under cProfile, for the shares. A function's own time goes to the
stage of the module it lives in; a built-in's (``math.sin``, ``min``, ``dict.get``, ...) to the stage of
each function that called it, in proportion to the time spent in it from there. The profiler slows the
loop down unevenly (it charges per call), so the stages' microseconds are the plain run's wall time per ms
times each stage's share of the profiled run: an estimate of the split, not a measurement of each stage.
"""

from __future__ import annotations

import argparse
import cProfile
import json
import pstats
import sys
import time
from collections import defaultdict
from pathlib import Path

if not any(Path(d, "hil").is_dir() for d in sys.path[1:] if d):  # not installed: this checkout's
    sys.path.insert(0, str(Path(__file__).resolve().parents[1]))

from hil import params as params_mod
from hil.app.sim import SimConfig, run_sim
from hil.control.design import make_design

# (stage, path fragment or code name) in order: the first match names a function's stage
STAGES = (
    ("plant", "firmware_sim/plant.py"), ("plant", "<free step>"), ("plant", "<free advance>"),
    ("bus timing", "firmware_sim/bus_timing.py"), ("bus timing", "_LockstepBus"),
    ("rig nodes", "firmware_sim/"),
    ("controller", "hil/control/"),
    ("node read/write", "hil/node/rig_io.py"), ("node cycle", "hil/node/control_node.py"),
    ("telemetry", "hil/node/telemetry.py"),
    ("FrameIO + hil-inproc", "hil/transport/"),
    ("codec", "hil/protocol/"), ("codec", "<codec"),
    ("runner", "hil/timing/"),
    ("sim loop", "hil/app/sim.py"),
)


def stage_of(func: tuple[str, int, str]) -> str | None:
    """The stage of a profiled function (file, line, name), None for a built-in or anything else."""
    where, _, name = func
    if where == "~":
        return None
    for stage, frag in STAGES:
        if frag in where or (frag == "_LockstepBus" and where.endswith("hil/app/sim.py") and name in
                             ("run_until", "flush", "_arrived_for_rig")):
            return stage
    return "other"


def split(stats: pstats.Stats) -> tuple[dict[str, float], dict[str, float]]:
    """(seconds per stage, seconds per function 'file:line name') of the profiled run's own times."""
    raw = stats.stats  # type: ignore[attr-defined]
    stages: dict[str, float] = defaultdict(float)
    funcs: dict[str, float] = defaultdict(float)
    for func, (_, _, tt, _, callers) in raw.items():
        name = f"{Path(func[0]).name}:{func[1]} {func[2]}" if func[0] != "~" else func[2]
        funcs[name] += tt
        stage = stage_of(func)
        if stage is not None:
            stages[stage] += tt
            continue
        total = sum(c[2] for c in callers.values()) or 1.0
        for caller, c in callers.items():  # a built-in's time, to its callers' stages
            stages[stage_of(caller) or "other"] += tt * c[2] / total
    return dict(stages), dict(funcs)


def main() -> int:
    ap = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    ap.add_argument("--duration", type=float, default=10.0, help="simulated seconds per run")
    ap.add_argument("--rate", type=float, default=1000.0, help="control rate [Hz]")
    ap.add_argument("--ideal-timing", action="store_true", help="frames arrive at once (no bus-timing model)")
    ap.add_argument("--top", type=int, default=25, help="functions to list")
    a = ap.parse_args()
    p = params_mod.load("default")
    design = make_design(p, kind="voltage", rate=a.rate)
    cfg = SimConfig(duration=a.duration, theta0=0.2, rate=a.rate, lockstep=True, ideal_timing=a.ideal_timing)
    run_sim(p, design, SimConfig(duration=0.5, rate=a.rate, ideal_timing=a.ideal_timing))  # warm the caches
    t0 = time.perf_counter()
    plain = run_sim(p, design, cfg).summary
    wall = time.perf_counter() - t0
    prof = cProfile.Profile()
    prof.enable()
    run_sim(p, design, cfg)
    prof.disable()
    stages, funcs = split(pstats.Stats(prof))
    ms = a.duration * 1e3
    total = sum(stages.values())
    us_per_ms = wall / ms * 1e6
    out = {
        "rate_hz": a.rate, "ideal_timing": a.ideal_timing, "sim_seconds": a.duration,
        "realtime_factor": plain["realtime_factor"], "wall_us_per_sim_ms": us_per_ms,
        "stages_us_per_sim_ms": {k: us_per_ms * v / total for k, v in sorted(stages.items(), key=lambda kv: -kv[1])},
        "stages_share": {k: v / total for k, v in sorted(stages.items(), key=lambda kv: -kv[1])},
        "top_functions_profiled_us_per_sim_ms": {k: v / ms * 1e6 for k, v in
                                                 sorted(funcs.items(), key=lambda kv: -kv[1])[:a.top]},
    }
    print(json.dumps(out, indent=2))
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
