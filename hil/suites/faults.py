"""The fault catalogue: each fault run in lock-step simulation, its outcome and the frames counted.

``hil faults`` runs every scenario and prints the table in docs/faults.md (``--json`` for machines).
For each run it checks that nothing was lost from the records: the CAN trace holds exactly the frames
the two sides put on the bus, and the telemetry has one row per cycle.

Each scenario is a :class:`hil.sweep.spec.RunSpec` of the run kind ``fault`` (:func:`scenario_specs`), so
the table runs on any sweep backend (serial, a local pool, Dask) with the same rows.
"""

from __future__ import annotations

import math
import tempfile
from collections import Counter
from dataclasses import dataclass
from pathlib import Path
from typing import Any

import can
import numpy as np

from firmware_sim.faults import parse_fault
from hil import params as params_mod
from hil.app.sim import SimConfig, SimResult, run_sim
from hil.control.design import Design
from hil.params import RigParams
from hil.sweep.execute import _design, run_kind
from hil.sweep.spec import RunSpec

FAULT_AT = 2.0  # s: every fault starts here, after the catch has settled


@dataclass(frozen=True)
class Scenario:
    """A row of the table: a label, the ``--fault`` specs, and what a safe rig must do."""

    label: str
    specs: tuple[str, ...]
    expect: str  # "balanced" or "stop"
    duration: float = 5.0


SCENARIOS = (
    Scenario("no fault", (), "balanced"),
    Scenario("10 % random encoder frame loss", ("drop-encoder:rate=0.1",), "balanced"),
    Scenario("encoder frames lost in bursts of 5 (2 %)", ("drop-encoder:rate=0.004,burst=5",), "balanced"),
    Scenario("encoder frames 2 cycles late", ("delay-encoder:cycles=2",), "balanced"),
    Scenario("30 % of encoder frames duplicated", ("duplicate-encoder:rate=0.3",), "balanced"),
    Scenario("20 % of encoder frames reordered", ("reorder-encoder:rate=0.2",), "balanced"),
    Scenario("5 % corrupted, CRC broken", ("corrupt-encoder:rate=0.05,crc=break",), "balanced"),
    Scenario("5 % corrupted, CRC recomputed", ("corrupt-encoder:rate=0.05,crc=keep",), "balanced"),
    Scenario("encoder glitch: +400 counts for one sample", (f"glitch-encoder:at={FAULT_AT},counts=400",), "balanced"),
    Scenario("babbling node on ID 0x001, 4 frames per ms", (f"babble:at={FAULT_AT}",), "balanced"),
    Scenario("stuck encoder", (f"stuck-encoder:at={FAULT_AT}",), "stop"),
    Scenario("encoder glitch: +400 counts from then on", (f"glitch-encoder:at={FAULT_AT},counts=400,samples=100000",),
             "stop"),
    Scenario("motor driver fault", (f"driver-fault:at={FAULT_AT}",), "stop"),
    Scenario("rig off the bus for 0.5 s", (f"bus-off:at={FAULT_AT},duration=0.5",), "stop"),
    Scenario("error frames on the bus", (f"bus-errors:at={FAULT_AT}",), "stop"),
    Scenario("foreign node on the motor command ID", (f"foreign-command:at={FAULT_AT}",), "stop"),
)


def _trace_counts(path: Path) -> Counter[str]:
    counts: Counter[str] = Counter()
    for msg in can.LogReader(str(path)):
        counts["error" if msg.is_error_frame else f"0x{msg.arbitration_id:03X}"] += 1
    return counts


def _zero_volt_time(t: np.ndarray, applied: np.ndarray, after: float) -> float | None:
    """First time >= ``after`` from which the applied voltage stays 0 to the end."""
    nonzero = np.nonzero((applied != 0.0) & (t >= after))[0]
    if nonzero.size == 0:
        return after
    last = nonzero[-1]
    return float(t[last + 1]) if last + 1 < t.size else None


def run_scenario(p: RigParams, design: Design, sc: Scenario, *, seed: int = 1, rig_params: RigParams | None = None,
                 ideal_timing: bool = False) -> dict[str, Any]:
    """Run one scenario and return its row (outcome, stop and 0 V times after the fault, frames).

    ``rig_params``: the simulated rig when it differs from ``p`` (``--rig-set``); ``ideal_timing``: frames
    and commands without bus timing."""
    faults = [parse_fault(s) for s in sc.specs]
    with tempfile.TemporaryDirectory() as tmp:
        trace = Path(tmp) / "trace.log"
        res: SimResult = run_sim(p, design, SimConfig(duration=sc.duration, theta0=0.2, seed=seed, faults=faults,
                                                      trace=str(trace), rig_params=rig_params,
                                                      ideal_timing=ideal_timing))
        in_trace = _trace_counts(trace)
    s = res.summary
    tel = res.node.telemetry.array()
    t = tel["t"]
    start = min((f.start for f in faults), default=math.nan)
    stopped = s["final_mode"] == "fault"
    stop_ms = zero_ms = None
    if stopped:
        stop_ms = (res.node.ctl.fault_time - start) * 1e3
        z = _zero_volt_time(t, tel["applied_voltage"], res.node.ctl.fault_time)
        zero_ms = None if z is None else (z - start) * 1e3
    on_bus = res.node.rig.io.stats["tx"] + res.rig.io.stats["tx"]
    before = t <= (res.node.ctl.fault_time if stopped else t[-1])
    f = s["frames"]
    return {
        "fault": sc.label,
        "spec": " ".join(f"--fault {x}" for x in sc.specs) or "(none)",
        "expected": sc.expect,
        "outcome": "balanced" if s["balanced"] else ("safe stop: " + s["reason"] if stopped else s["final_mode"]),
        "ok": (s["balanced"] if sc.expect == "balanced" else stopped and zero_ms is not None),
        "stop_after_ms": stop_ms,
        "zero_volts_after_ms": zero_ms,
        "max_abs_theta_before_stop_rad": float(np.max(np.abs(tel["theta_true"][before]))),
        "max_abs_x_before_stop_m": float(np.max(np.abs(tel["x_true"][before]))),
        "end_stop_impacts": s["end_stop_impacts"],
        "injected": f["rig"]["faults_injected"],
        "controller_dropped": f["controller"]["dropped"],
        "rig_dropped": f["rig"]["dropped"],
        "samples_lost": f["controller"]["samples_lost_by_counter"],
        "frames_on_bus": on_bus,
        "frames_in_trace": sum(in_trace.values()),
        "telemetry_rows": len(t),
        "cycles": s["cycles"],
        "records_complete": sum(in_trace.values()) == on_bus and len(t) == s["cycles"],
    }


ROW_COLUMNS = ("fault", "spec", "expected", "outcome", "ok", "stop_after_ms", "zero_volts_after_ms",
               "max_abs_theta_before_stop_rad", "max_abs_x_before_stop_m", "end_stop_impacts", "injected",
               "controller_dropped", "rig_dropped", "samples_lost", "frames_on_bus", "frames_in_trace",
               "telemetry_rows", "cycles", "records_complete")


EXPECTATIONS = ("balanced", "stop")


def fault_options(spec: RunSpec) -> dict[str, Any]:
    """The ``fault`` kind's options, checked: ``label`` (the row's name), ``expect`` (one of
    :data:`EXPECTATIONS`) and, optionally, ``ideal_timing``."""
    opts = dict(spec.options)
    unknown = set(opts) - {"label", "expect", "ideal_timing"}
    if unknown:
        raise ValueError(f"unknown option(s) {', '.join(sorted(unknown))} of a fault run; known: label, expect, "
                         "ideal_timing")
    if not isinstance(opts.get("label"), str):
        raise ValueError(f"option label: expected the scenario's name, got {opts.get('label')!r}")
    if opts.get("expect") not in EXPECTATIONS:
        raise ValueError(f"option expect: one of {', '.join(EXPECTATIONS)}, got {opts.get('expect')!r}")
    if not isinstance(opts.get("ideal_timing", False), bool):
        raise ValueError(f"option ideal_timing: expected true or false, got {opts['ideal_timing']!r}")
    return opts


@run_kind("fault", ROW_COLUMNS, options=fault_options)
def run_fault_kind(spec: RunSpec) -> dict[str, Any]:
    """The run kind ``fault``: :func:`run_scenario` of the scenario ``spec`` describes (its label and
    expectation in ``options``, its fault specs in ``faults``) under the design of ``params`` + ``set_``,
    on the rig of ``params`` + ``set_`` + ``rig_set``."""
    opts = fault_options(spec)
    sc = Scenario(str(opts["label"]), spec.faults, str(opts["expect"]), spec.duration)
    p = params_mod.load(spec.params, spec.set_)
    rig = params_mod.rig_override(p, spec.rig_set) if spec.rig_set else None
    design = _design(spec.params, spec.set_, None, None, None)
    return run_scenario(p, design, sc, seed=spec.seed, rig_params=rig,
                        ideal_timing=bool(opts.get("ideal_timing", False)))


def scenario_specs(params: str = "default", overrides: tuple[str, ...] = (), rig_set: tuple[str, ...] = (), *,
                   seed: int = 1, ideal_timing: bool = False,
                   scenarios: tuple[Scenario, ...] = SCENARIOS) -> list[RunSpec]:
    """One ``fault`` run per scenario, in the table's order; every run has the table's one ``seed``."""
    extra = (("ideal_timing", True),) if ideal_timing else ()
    return [RunSpec(index=i, kind="fault", params=params, set_=tuple(overrides), rig_set=tuple(rig_set),
                    faults=sc.specs, theta0=0.2, duration=sc.duration, seed=seed,
                    options=(("expect", sc.expect), ("label", sc.label), *extra))
            for i, sc in enumerate(scenarios)]


def table_row(row: dict[str, Any]) -> dict[str, Any]:
    """A sweep row as the table's row: the run's id, seed and wall time left out (``error`` stays)."""
    return {k: v for k, v in row.items() if k not in ("run", "seed", "wall_s")}


def _fmt_counts(d: dict[str, int]) -> str:
    return ", ".join(f"{k} {v}" for k, v in sorted(d.items())) or "-"


def run_all(p: RigParams, design: Design, *, seed: int = 1) -> list[dict[str, Any]]:
    """Every scenario's row."""
    return [run_scenario(p, design, sc, seed=seed) for sc in SCENARIOS]


def markdown(rows: list[dict[str, Any]]) -> str:
    """The table as Markdown."""
    out = ["| fault | outcome | stop after | 0 V after | max abs theta until then | injected | "
           "dropped by the controller | dropped by the rig | trace = bus, rows = cycles |",
           "|---|---|---|---|---|---|---|---|---|"]
    for r in rows:
        if r.get("error"):
            out.append(f"| {r.get('fault', r.get('run'))} | ERROR: {r['error']} | - | - | - | - | - | - | - |")
            continue
        stop = "-" if r["stop_after_ms"] is None else f"{r['stop_after_ms']:.0f} ms"
        zero = "-" if r["zero_volts_after_ms"] is None else f"{r['zero_volts_after_ms']:.0f} ms"
        records = f"{r['frames_in_trace']} = {r['frames_on_bus']}, {r['telemetry_rows']} = {r['cycles']}"
        outcome = f"**{r['outcome']}**" if r["ok"] else f"UNEXPECTED: {r['outcome']}"
        out.append(
            f"| {r['fault']} (`{r['spec']}`) | {outcome}"
            f" | {stop} | {zero} | {math.degrees(r['max_abs_theta_before_stop_rad']):.1f} deg | "
            f"{_fmt_counts(r['injected'])} | "
            f"{_fmt_counts(r['controller_dropped'])} | {_fmt_counts(r['rig_dropped'])} | "
            f"{records}{'' if r['records_complete'] else ' **MISMATCH**'} |")
    return "\n".join(out)
