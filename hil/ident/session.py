"""Running the experiments: against an in-process simulated rig in lock-step, or against any bus in real time.

Either way the identifier sees the rig only through the codec and :class:`hil.node.rig_io.RigInterface`
(counts calibrated by the START parameters) and keeps every frame it sent and received; the simulated rig
is built from parameters the identifier is never shown. The run always ends with 0 V and disable.
"""

from __future__ import annotations

import math
import sys
import time
import uuid
from collections.abc import Callable
from dataclasses import dataclass, field
from typing import Any, TextIO

import can

from hil.ident.experiments import Experiments, Safety, plan
from hil.ident.record import Collector, Record, from_messages
from hil.node.rig_io import RigInterface
from hil.params import RigParams
from hil.protocol import DriverStatus, controller_ids, default_codec
from hil.timing import RealClock, SimClock, run_fixed_rate
from hil.transport import BusOptions, open_frame_io

STOP_FRAMES = 3  # disabled 0 V commands sent at the end, one per period
RECENTRE_MARGIN_S = 1.0  # the loop runs this much (twice) past t_max: the programme's own limit ends it first


@dataclass
class Session:
    """What a run of the experiments left: the frames, their record, the programme (its log, its reason)."""

    messages: list[can.Message]
    record: Record
    experiments: Experiments
    rig_seconds: float
    wall_seconds: float
    rig: Any = None  # the in-process rig (tests look at its driver); None against a bus
    notes: list[str] = field(default_factory=list)


def driver_fault(status: DriverStatus | None) -> str | None:
    """What a driver status reports as a fault that must end the experiments, or None."""
    if status is None:
        return None
    if status.fault_latched:
        return "fault latched"
    if status.end_stop_neg or status.end_stop_pos:
        return "end stop"
    return None


class Progress:
    """Progress on ``stream`` (what runs, time left), at most every ``every`` s of wall time; off when
    ``enabled`` is False (not a tty, --quiet)."""

    def __init__(self, stream: TextIO = sys.stderr, enabled: bool | None = None, every: float = 0.5) -> None:
        self.stream = stream
        self.enabled = stream.isatty() if enabled is None else enabled
        self.every, self._last = every, -math.inf
        self._shown = False

    def __call__(self, exp: Experiments, now: float) -> None:
        wall = time.monotonic()
        if not self.enabled or wall - self._last < self.every:
            return
        self._last = wall
        n = len(exp.segments)
        self.stream.write(f"\rhil identify: {exp.phase:<9} segment {min(exp.index + 1, n)}/{n}, "
                          f"about {exp.time_left(now):4.0f} s of rig time left ")
        self.stream.flush()
        self._shown = True

    def close(self) -> None:
        """End the progress line."""
        if self._shown:
            self.stream.write("\n")
            self.stream.flush()


def _last_ref(ri: RigInterface) -> int:
    """The counter of the newest sample taken: the SampleRef of a command (0 before any)."""
    return ri.last_sample.counter if ri.last_sample is not None else 0


def _cycle_body(ri: RigInterface, exp: Experiments, now: float) -> None:
    """One cycle: read, the programme's command, write it naming the newest sample it answers (SampleRef)."""
    r = ri.read(now)
    theta = x = None
    if r.sample is not None:
        enc = ri.enc  # unwrapped: a hanging pendulum sits at +-pi, where the wrapped angle jumps
        x = enc.cart_sign * (r.sample.cart_count + 0.5) * enc.cart_m_per_count + enc.cart_offset_m
        theta = enc.pend_sign * (r.sample.pend_count + 0.5) * enc.pend_rad_per_count + enc.pend_offset_rad
    v, en = exp.update(now, x, theta, driver_fault=driver_fault(r.status))
    ri.write(now, v, en, _last_ref(ri))


def run_lockstep(true_p: RigParams, start: RigParams, safety: Safety, *, rate: float = 1000.0,
                 should_stop: Callable[[], bool] = lambda: False, progress: Progress | None = None,
                 segments: list | None = None) -> Session:
    """The experiments against a rig simulated from ``true_p`` (hanging at rest), in lock-step at ``rate``.

    The identifier's side knows only ``start`` (calibration, the expected pendulum frequency).
    """
    from firmware_sim.rig import Rig  # the simulated rig: only this entry point needs it

    codec = default_codec()
    clock = SimClock()
    bus = BusOptions.virtual(f"hil-ident-{uuid.uuid4().hex[:12]}")
    collector = Collector()
    ctl_io = open_frame_io(bus, clock.now, accept=controller_ids(codec), listener=collector)
    rig_io = open_frame_io(bus, clock.now)
    rig = Rig(true_p, rig_io, codec=codec, theta0=math.pi, t0=clock.now())
    ri = RigInterface(ctl_io, codec, start.encoders)
    exp = Experiments(segments if segments is not None else plan(start, safety), safety)
    period = 1.0 / rate
    wall0 = time.perf_counter()

    def cycle(k: int, t: float) -> bool:
        while (due := rig.next_due()) <= t + 1e-12:
            rig.tick(due)
        rig.advance_to(t)
        if should_stop():
            exp.stop(t, "interrupted")
        _cycle_body(ri, exp, t)
        rig.poll(t)
        if progress is not None:
            progress(exp, t)
        return not exp.finished

    try:
        run_fixed_rate(clock, period, cycle, duration=safety.t_max + 2 * RECENTRE_MARGIN_S)
        exp.stop(clock.now(), "time limit")
        for _ in range(STOP_FRAMES):
            t = clock.now()
            while (due := rig.next_due()) <= t + 1e-12:
                rig.tick(due)
            ri.write(t, 0.0, False, _last_ref(ri))
            rig.poll(t)
            clock.sleep_until(t + period)
    finally:
        if progress is not None:
            progress.close()
        ctl_io.shutdown()
        rig_io.shutdown()
    wall = time.perf_counter() - wall0
    return Session(collector.messages, from_messages(collector.messages, codec), exp,
                   rig_seconds=clock.now(), wall_seconds=wall, rig=rig)


def run_on_bus(start: RigParams, safety: Safety, bus: BusOptions, *, rate: float = 1000.0,
               should_stop: Callable[[], bool] = lambda: False, progress: Progress | None = None,
               segments: list | None = None) -> Session:
    """The experiments against the rig on ``bus``, in real time at ``rate``; 0 V and disable at the end."""
    codec = default_codec()
    clock = RealClock()
    collector = Collector()
    io = open_frame_io(bus, clock.now, accept=controller_ids(codec), backend_stamps=True, listener=collector)
    ri = RigInterface(io, codec, start.encoders)
    exp = Experiments(segments if segments is not None else plan(start, safety), safety)
    period = 1.0 / rate
    wall0 = time.perf_counter()
    t0 = clock.now()

    def cycle(k: int, t: float) -> bool:
        now = clock.now()
        if should_stop():
            exp.stop(now, "interrupted")
        _cycle_body(ri, exp, now)
        if progress is not None:
            progress(exp, now)
        return not exp.finished

    try:
        run_fixed_rate(clock, period, cycle, duration=safety.t_max + 2 * RECENTRE_MARGIN_S, should_stop=None)
    finally:
        exp.stop(clock.now(), "time limit")
        for _ in range(STOP_FRAMES):
            ri.write(clock.now(), 0.0, False, _last_ref(ri))
            time.sleep(period)
        if progress is not None:
            progress.close()
        io.shutdown()
    return Session(collector.messages, from_messages(collector.messages, codec), exp,
                   rig_seconds=clock.now() - t0, wall_seconds=time.perf_counter() - wall0)
