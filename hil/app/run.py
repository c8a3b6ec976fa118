"""``hil run``: the controller process against a rig on any python-can bus, in real time."""

from __future__ import annotations

import math
import sys
import time
from collections.abc import Callable
from dataclasses import dataclass, field
from typing import IO, Any

import can

from hil.app.outcome import (
    INTERRUPTED_ENDS,
    controller_outcome,
    describe_end,
    end_reason,
    is_balanced,
    swing_summary,
)
from hil.app.status import write_line
from hil.control.controller import Controller, Mode, Supervision
from hil.control.design import Design
from hil.control.swingup import SwingUp
from hil.node.control_node import ControlNode
from hil.node.rig_io import RigInterface
from hil.node.telemetry import DEFAULT_WINDOW_S, RunStats, Telemetry
from hil.params import RigParams
from hil.protocol import controller_ids, default_codec
from hil.timing import LoopTiming, Tuning, phase_lock, run_fixed_rate, tuned
from hil.transport import BusOptions, open_frame_io


@dataclass(frozen=True)
class RunOptions:
    """How ``hil run`` runs: the bus, how long [s] (None: until stopped), a CAN trace file, whether to
    re-arm after stale data or a limit, the loop's tuning, the phase lead after each encoder frame [s]
    (None: free-running deadlines), the telemetry file and window, and whether to print the waiting line."""

    bus: BusOptions
    duration: float | None = None
    trace: str | None = None
    recover: bool = False
    swing_up: bool = False  # swing up from hanging (docs/swing-up.md)
    tuning: Tuning = field(default_factory=Tuning)
    lead: float | None = 100e-6
    telemetry: str | None = None  # the telemetry file, streamed as the run goes
    window_s: float = DEFAULT_WINDOW_S  # run time kept in memory for the plot [s]
    status: bool = False  # a waiting-for-the-rig line on stderr while no encoder sample has come


def run_summary(node: ControlNode, timing: LoopTiming, wall: float, *, bus: str = "") -> dict[str, Any]:
    """Summary of a run against a bus (no truth: the estimate stands in for it), from the telemetry's
    running statistics (the whole run, however long); the angle and position fields are None when no
    encoder sample came (``bus`` names where none came from)."""
    ctl = node.ctl
    st = node.telemetry.stats
    seen = st.rows_with_sample > 0

    def data(v: float) -> float | None:
        return v if seen else None

    summary = {
        "balanced": is_balanced(ctl, st.final_theta, clean_ends=INTERRUPTED_ENDS) if seen else False,
        **controller_outcome(ctl, st.t_first if st.rows else 0.0),
        "settle_time_s": st.settle_time() if seen else None,
        "max_abs_theta_rad": data(st.max_abs_theta),
        "max_abs_x_m": data(st.max_abs_x),
        "final_theta_rad": data(st.final_theta),
        "final_x_m": data(st.final_x),
        "max_abs_voltage_v": st.max_abs_voltage if st.rows else None,
        "voltage_limit_v": ctl.sup.v_limit,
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
        "compute_us": st.compute.percentiles_us(),
        "sample_age_us": st.sample_age.percentiles_us(),
        "wall_seconds": wall,
    }
    summary["outcome"] = describe_end(summary, ctl, st, bus=bus)
    return summary


class WaitingLine:
    """While no encoder sample has come, a line on ``stream`` after ``first`` [s] ("waiting for the rig on
    IFACE/CHANNEL (no EncoderSample yet)...") and a status every ``every`` [s]; one line when the rig
    appears after it was waited for."""

    def __init__(self, where: str, stream: IO[str], *, first: float = 1.0, every: float = 5.0) -> None:
        self.where, self.stream, self.first, self.every = where, stream, first, every
        self.t0: float | None = None
        self.next = math.inf
        self.waited = False
        self.done = False

    def update(self, t: float, stats: RunStats) -> None:
        """Called each cycle at time ``t`` [s] with the telemetry's statistics."""
        if self.done:
            return
        if self.t0 is None:
            self.t0, self.next = t, t + self.first
        if stats.rows_with_sample:
            self.done = True
            if self.waited:
                self._say(f"rig on {self.where}: first EncoderSample after {t - self.t0:.1f} s")
            return
        if t >= self.next:
            self._say(f"waiting for the rig on {self.where} (no EncoderSample yet)..." if not self.waited else
                      f"still waiting for the rig on {self.where}: no EncoderSample in {t - self.t0:.0f} s")
            self.waited = True
            self.next = t + self.every

    def _say(self, line: str) -> None:
        """One status line; a terminal that has gone away (EIO, a closed pipe) ends the lines, not the run."""
        if self.stream is not None and not write_line(self.stream, f"hil run: {line}\n"):
            self.stream = None


def bus_name(bus: BusOptions) -> str:
    """INTERFACE/CHANNEL of a bus, as a user gave them."""
    return f"{bus.interface or '(config)'}/{bus.channel or '(config)'}"


def run_controller(p: RigParams, design: Design, opts: RunOptions, *,
                   should_stop: Callable[[], bool | str]) -> tuple[dict[str, Any], ControlNode]:
    """Open the bus, run the control loop until the duration, a fault or ``should_stop``; always safe-stop
    (with the signal's name as the reason when ``should_stop()`` returns one)."""
    codec = default_codec()
    clock = opts.tuning.clock()
    logger = can.Logger(opts.trace) if opts.trace else None
    io = open_frame_io(opts.bus, clock.now, accept=controller_ids(codec), backend_stamps=True, listener=logger)
    ctl = Controller(design, Supervision.from_params(p), recover=opts.recover,
                     swing=SwingUp.from_params(p) if opts.swing_up else None)
    period = design.dt
    telemetry = Telemetry.open(opts.telemetry, period=period, window_s=opts.window_s)
    node = ControlNode(RigInterface(io, codec, p.encoders), ctl, telemetry=telemetry)
    where = bus_name(opts.bus)
    waiting = WaitingLine(where, sys.stderr) if opts.status else None
    stats = telemetry.stats
    wall0 = time.perf_counter()

    def cycle(k: int, t: float) -> bool:
        now = clock.now()
        mode = node.cycle(now, period)
        if waiting is not None:
            waiting.update(now, stats)
        return mode != Mode.FAULT or (ctl.recover and ctl.fault_kind in ("stale", "limit"))

    timing = LoopTiming(capacity=0, period=period)
    reason = "end of run"
    t_start = clock.now()  # the swing-up's phases are timed from here
    try:
        lock = None if opts.lead is None else phase_lock(lambda: node.rig.last_sample_time, period, opts.lead)
        with tuned(opts.tuning):
            timing = run_fixed_rate(clock, period, cycle, duration=opts.duration, should_stop=should_stop,
                                    phase=lock, prealloc=opts.tuning.prealloc, keep=False)
        reason = end_reason(should_stop())
    finally:
        node.safe_stop(clock.now(), reason)
        telemetry.close()
        if logger is not None:
            logger.stop()
        io.shutdown()
    summary = run_summary(node, timing, time.perf_counter() - wall0, bus=where)
    if ctl.swing is not None:
        summary["swing_up"] = swing_summary(ctl, t_start)
    return summary, node
