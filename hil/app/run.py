"""``hil run``: the controller process against a rig on any python-can bus, in real time."""

from __future__ import annotations

import argparse
import math
import time
from collections.abc import Callable
from typing import Any

import can

from hil.transport.frame_io import FrameIO, bus_from_args, filter_ids, id_filters, wall_offset
from hil.cli.main import tuning_from_args
from hil.node.control_node import ControlNode
from hil.control.controller import Controller, Mode, Supervision
from hil.control.design import Design
from hil.timing import LoopTiming, Tuning, phase_lock, run_fixed_rate, tuned
from hil.params import RigParams
from hil.protocol import default_codec
from hil.node.rig_io import RigInterface
from hil.node.telemetry import percentiles_us

SETTLE_BAND = math.radians(0.5)


def controller_filters() -> list[dict[str, int]]:
    """Kernel filters for the IDs the controller takes (its own command ID too: to see foreign senders)."""
    ids = default_codec().ids
    return id_filters([ids[n] for n in ("EncoderSample", "DriverStatus", "HeartbeatEncoder", "HeartbeatDriver",
                                         "MotorCommand")])


def run_summary(node: ControlNode, timing: LoopTiming, wall: float) -> dict[str, Any]:
    """Summary of a run against a bus (no truth: the estimate stands in for it)."""
    ctl = node.ctl
    tel = node.telemetry.array()
    compute = tel["t_read"] + tel["t_estimate"] + tel["t_control"] + tel["t_write"]
    theta = ctl.estimator.state[0]
    return {
        "balanced": bool(ctl.mode in (Mode.BALANCING, Mode.STOPPED) and ctl.balance_start is not None
                         and ctl.reason in ("", "end of run", "SIGINT", "SIGTERM") and abs(theta) < SETTLE_BAND),
        "final_mode": ctl.mode.name.lower(),
        "reason": ctl.reason,
        "faults": [{"t_s": t - (tel["t"][0] if tel["t"].size else 0.0), "reason": why} for t, why in ctl.faults],
        "recoveries": ctl.recoveries,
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


def run_controller(p: RigParams, design: Design, args: argparse.Namespace, *,
                   should_stop: Callable[[], bool]) -> tuple[dict[str, Any], ControlNode]:
    """Open the bus, run the control loop until the duration, a fault or ``should_stop``; always safe-stop."""
    codec = default_codec()
    tuning = tuning_from_args(args) if hasattr(args, "no_tuning") else Tuning()
    clock = tuning.clock()
    filters = controller_filters()
    bus = bus_from_args(args, can_filters=filters)
    logger = can.Logger(args.trace) if getattr(args, "trace", None) else None
    io = FrameIO(bus, time_source=clock.now, listener=logger, bus_time_offset=wall_offset(clock.now),
                 accept_ids=filter_ids(filters))
    ctl = Controller(design, Supervision.from_params(p), recover=getattr(args, "recover", False))
    node = ControlNode(RigInterface(io, codec, p.encoders), ctl)
    period = design.dt
    wall0 = time.perf_counter()

    def cycle(k: int, t: float) -> bool:
        mode = node.cycle(clock.now(), period)
        return mode != Mode.FAULT or (ctl.recover and ctl.fault_kind in ("stale", "limit"))

    timing = LoopTiming(capacity=0, period=period)
    try:
        lead = getattr(args, "lead_us", None)
        lock = None if lead is None or lead < 0 else phase_lock(lambda: node.rig.last_sample_time, period,
                                                                  lead * 1e-6)
        with tuned(tuning):
            timing = run_fixed_rate(clock, period, cycle, duration=args.duration, should_stop=should_stop,
                                    phase=lock, prealloc=tuning.prealloc)
    finally:
        node.safe_stop(clock.now(), "end of run")
        if logger is not None:
            logger.stop()
        io.shutdown()
    return run_summary(node, timing, time.perf_counter() - wall0), node
