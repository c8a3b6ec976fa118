#!/usr/bin/env python3
"""Where a lock-step millisecond goes: the loop's wall time per simulated ms, split by stage (JSON out).

    python3 tools/loop_profile.py [--duration 10] [--rate 1000] [--ideal-timing] [--top 25] [--perf]

Runs ``hil sim``'s lock-step loop (the default rig and design) twice in this process: once plainly, for the
wall time per simulated ms, and once under cProfile, for the shares. A function's own time goes to the
stage of the module it lives in; a built-in's (``math.sin``, ``min``, ``dict.get``, ...) to the stage of
each function that called it, in proportion to the time spent in it from there. The profiler slows the
loop down unevenly (it charges per call), so the stages' microseconds are the plain run's wall time per ms
times each stage's share of the profiled run: an estimate of the split, not a measurement of each stage.

With ``--perf`` the profiled run is sampled by Linux ``perf`` (call graphs through DWARF, recording only
while that run goes) instead of cProfile: for a compiled copy (``tools/compiled_copy.py``; run the tool
with ``PYTHONPATH`` at it), whose compiled functions cProfile does not see. A sample goes to the stage of
the innermost compiled function on its stack (the C API it called, the allocator, ... included), and
perf costs the loop nothing per call. Needs ``perf`` and permission to sample (root here).
"""

from __future__ import annotations

import argparse
import cProfile
import json
import os
import pstats
import re
import subprocess
import sys
import tempfile
import time
from collections import defaultdict
from pathlib import Path

if not any(Path(d, "hil").is_dir() for d in sys.path[1:] if d):  # not installed: this checkout's
    sys.path.insert(0, str(Path(__file__).resolve().parents[1]))

from hil import params as params_mod
from hil.app.sim import SimConfig, run_sim
from hil.control.design import make_design

REPO = Path(__file__).resolve().parents[1]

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


# a compiled function's C name: __pyx_pw_ / __pyx_pf_ / __pyx_f_, then the module's and the class's names each
# prefixed by its length, then the function's name prefixed by Cython's running index (3hil_4node_6rig_io_
# 12RigInterface_3read)
_PYX = re.compile(r"^__pyx_(?:pw|pf|f)_(.*)$")


def demangle(symbol: str) -> list[str] | None:
    """The names in a compiled function's C symbol (``__pyx_pw_3hil_4node_6rig_io_12RigInterface_3read`` ->
    hil, node, rig_io, RigInterface, read), None for any other symbol."""
    m = _PYX.match(symbol.split(".")[0])  # (a clone's suffix: .constprop.0, .isra.0)
    if m is None:
        return None
    rest, names = m.group(1), []
    while rest:
        n = re.match(r"_?(\d+)", rest)
        if n is None:
            if names:  # an unprefixed tail (a function Cython names without an index)
                names.append(rest.lstrip("_"))
            break
        length, tail = int(n.group(1)), rest[n.end():]
        after = tail[length:]
        if len(tail) >= length and (not after or after.startswith("_")):
            names.append(tail[:length])
            rest = after
        else:  # the last name, after its index
            names.append(tail)
            break
    return names or None


def perf_stage(names: list[str]) -> str:
    """The stage (:data:`STAGES`) of a compiled function by its names."""
    dotted = ".".join(names)
    if dotted.startswith("firmware_sim._accel"):
        return "bus timing" if "data_frame_bits" in names else "plant"
    if dotted.startswith("hil._generated_built"):  # generated sources: the codec's, or the steady filter's
        return "codec" if {"encode", "encode_values", "decode"} & set(names) else "controller"
    for k in range(len(names), 0, -1):  # the module: the longest run of names that is a file of ours
        path = "/".join(names[:k]) + ".py"
        if (REPO / path).exists():
            return stage_of((path, 0, names[-1])) or "other"
    return "other"


def perf_split(script: str) -> tuple[dict[str, float], dict[str, float]]:
    """(samples per stage, samples per compiled function) of ``perf script -F comm,ip,sym`` output."""
    stages: dict[str, float] = defaultdict(float)
    funcs: dict[str, float] = defaultdict(float)
    stack: list[str] = []

    def close() -> None:
        for sym in stack:
            names = demangle(sym)
            if names is not None:
                stages[perf_stage(names)] += 1
                funcs[".".join(names)] += 1
                return
        if stack:
            stages["other"] += 1

    for line in script.splitlines():
        parts = line.split()
        if line and not line[0].isspace():  # a sample's first line: the command
            close()
            stack = []
        elif len(parts) >= 2:
            stack.append(parts[1])
    close()
    return dict(stages), dict(funcs)


def perf_profile(argv: list[str]) -> tuple[dict[str, float], dict[str, float]]:
    """Run this tool's profiled run (``--perf-child``) under ``perf record``, enabled only around that run."""
    with tempfile.TemporaryDirectory() as tmp:
        ctl, ack, data = (os.path.join(tmp, n) for n in ("ctl", "ack", "perf.data"))
        os.mkfifo(ctl)
        os.mkfifo(ack)
        cmd = ["perf", "record", "-q", "-F", "1999", "--call-graph", "dwarf,16384", "-D", "-1",
               "--control", f"fifo:{ctl},{ack}", "-o", data, "--", sys.executable, __file__, *argv,
               "--perf-child", f"{ctl},{ack}"]
        subprocess.run(cmd, check=True, stdout=subprocess.DEVNULL)
        script = subprocess.run(["perf", "script", "-i", data, "-F", "comm,ip,sym"], check=True,
                                capture_output=True, text=True).stdout
    return perf_split(script)


def _perf_control(fifos: str, command: str) -> None:
    ctl, ack = fifos.split(",")
    with open(ctl, "w") as fh:
        fh.write(command + "\n")
    with open(ack) as fh:
        fh.readline()


def main() -> int:
    ap = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    ap.add_argument("--duration", type=float, default=10.0, help="simulated seconds per run")
    ap.add_argument("--rate", type=float, default=1000.0, help="control rate [Hz]")
    ap.add_argument("--ideal-timing", action="store_true", help="frames arrive at once (no bus-timing model)")
    ap.add_argument("--top", type=int, default=25, help="functions to list")
    ap.add_argument("--perf", action="store_true", help="sample the profiled run with Linux perf (a compiled copy)")
    ap.add_argument("--perf-child", help=argparse.SUPPRESS)  # the run under perf: its control fifos
    a = ap.parse_args()
    p = params_mod.load("default")
    design = make_design(p, kind="voltage", rate=a.rate)
    cfg = SimConfig(duration=a.duration, theta0=0.2, rate=a.rate, lockstep=True, ideal_timing=a.ideal_timing)
    run_sim(p, design, SimConfig(duration=0.5, rate=a.rate, ideal_timing=a.ideal_timing))  # warm the caches
    t0 = time.perf_counter()
    plain = run_sim(p, design, cfg).summary
    wall = time.perf_counter() - t0
    if a.perf_child:
        _perf_control(a.perf_child, "enable")
        run_sim(p, design, cfg)
        _perf_control(a.perf_child, "disable")
        return 0
    if a.perf:
        stages, funcs = perf_profile([arg for arg in sys.argv[1:] if arg != "--perf"])
    else:
        prof = cProfile.Profile()
        prof.enable()
        run_sim(p, design, cfg)
        prof.disable()
        stages, funcs = split(pstats.Stats(prof))
    ms = a.duration * 1e3
    total = sum(stages.values()) or 1.0
    us_per_ms = wall / ms * 1e6
    profiled = "samples_share" if a.perf else "profiled_us_per_sim_ms"
    out = {
        "rate_hz": a.rate, "ideal_timing": a.ideal_timing, "sim_seconds": a.duration,
        "profiler": "perf" if a.perf else "cProfile",
        "realtime_factor": plain["realtime_factor"], "wall_us_per_sim_ms": us_per_ms,
        "stages_us_per_sim_ms": {k: us_per_ms * v / total for k, v in sorted(stages.items(), key=lambda kv: -kv[1])},
        "stages_share": {k: v / total for k, v in sorted(stages.items(), key=lambda kv: -kv[1])},
        f"top_functions_{profiled}": {k: (v / total if a.perf else v / ms * 1e6) for k, v in
                                      sorted(funcs.items(), key=lambda kv: -kv[1])[:a.top]},
    }
    print(json.dumps(out, indent=2))
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
