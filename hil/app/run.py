"""``hil run``: the controller process against a rig on any python-can bus, in real time."""

from __future__ import annotations

import time
from collections.abc import Callable
from dataclasses import dataclass, field
from typing import Any

import can

from hil.app.outcome import INTERRUPTED_ENDS, controller_outcome, is_balanced
from hil.control.controller import Controller, Mode, Supervision
from hil.control.design import Design
from hil.control.swingup import SwingUp
from hil.node.control_node import ControlNode
from hil.node.rig_io import RigInterface
from hil.node.telemetry import percentiles_us
from hil.params import RigParams
from hil.protocol import controller_ids, default_codec
from hil.timing import LoopTiming, Tuning, phase_lock, run_fixed_rate, tuned
from hil.transport import BusOptions, open_frame_io


@dataclass(frozen=True)
class RunOptions:
    """How ``hil run`` runs: the bus, how long [s] (None: until stopped), a CAN trace file, whether to
    re-arm after stale data or a limit, the loop's tuning, and the phase lead after each encoder frame [s]
    (None: free-running deadlines)."""

    bus: BusOptions
    duration: float | None = None
    trace: str | None = None
    recover: bool = False
    swing_up: bool = False  # swing up from hanging (docs/swing-up.md)
    tuning: Tuning = field(default_factory=Tuning)
    lead: float | None = 100e-6


def run_summary(node: ControlNode, timing: LoopTiming, wall: float) -> dict[str, Any]:
    """Summary of a run against a bus (no truth: the estimate stands in for it)."""
    ctl = node.ctl
    tel = node.telemetry.array()
    compute = tel["t_read"] + tel["t_estimate"] + tel["t_control"] + tel["t_write"]
    theta = ctl.estimator.state[0]
    return {
        "balanced": is_balanced(ctl, theta, clean_ends=INTERRUPTED_ENDS),
        **controller_outcome(ctl, tel["t"][0] if tel["t"].size else 0.0),
        "final_theta_rad": theta,
        "final_x_m": ctl.estimator.state[2],
        "max_abs_voltage_v": float(abs(tel["voltage"]).max()) if tel["voltage"].size else 0.0,
        "cycles": timing.cycles,
        "deadline_misses": timing.misses,
        "skipped_cycles": timing.skipped,
        "frames": {"sent": dict(node.rig.tx), "received": dict(node.rig.rx),
                   "samples_lost_by_counter": node.rig.sample_counter.lost, "io": dict(node.rig.io.stats),
                   # decoded samples the controller would not take: outside its innovation gate, or a jump
                   # beyond what the physics allows since the last one taken (each a predict-only cycle)
                   "samples_refused": {"innovation_gate": ctl.gated, "implausible": ctl.gate.rejected}},
        "bus_state": node.rig.io.state(),
        "last_bus_error": node.rig.io.last_error,
        "compute_us": percentiles_us(compute),
        "sample_age_us": percentiles_us(tel["sample_age"]),
        "wall_seconds": wall,
    }


def run_controller(p: RigParams, design: Design, opts: RunOptions, *,
                   should_stop: Callable[[], bool]) -> tuple[dict[str, Any], ControlNode]:
    """Open the bus, run the control loop until the duration, a fault or ``should_stop``; always safe-stop."""
    codec = default_codec()
    clock = opts.tuning.clock()
    logger = can.Logger(opts.trace) if opts.trace else None
    io = open_frame_io(opts.bus, clock.now, accept=controller_ids(codec), backend_stamps=True, listener=logger)
    ctl = Controller(design, Supervision.from_params(p), recover=opts.recover,
                     swing=SwingUp.from_params(p) if opts.swing_up else None)
    node = ControlNode(RigInterface(io, codec, p.encoders), ctl)
    period = design.dt
    wall0 = time.perf_counter()

    def cycle(k: int, t: float) -> bool:
        mode = node.cycle(clock.now(), period)
        return mode != Mode.FAULT or (ctl.recover and ctl.fault_kind in ("stale", "limit"))

    timing = LoopTiming(capacity=0, period=period)
    try:
        lock = None if opts.lead is None else phase_lock(lambda: node.rig.last_sample_time, period, opts.lead)
        with tuned(opts.tuning):
            timing = run_fixed_rate(clock, period, cycle, duration=opts.duration, should_stop=should_stop,
                                    phase=lock, prealloc=opts.tuning.prealloc)
    finally:
        node.safe_stop(clock.now(), "end of run")
        if logger is not None:
            logger.stop()
        io.shutdown()
    return run_summary(node, timing, time.perf_counter() - wall0), node
