"""Rig and controller together in one process on python-can's ``virtual`` bus.

Both sides go through the same codec, nodes and hardware interface as on a real bus. Two ways to run:

- lock-step (``lockstep=True``): a :class:`SimClock`; each control period the rig first runs every
  event due up to the deadline (encoder samples, status, heartbeats), then the controller cycles. By
  default every frame crosses a modelled bus (:class:`_LockstepBus`: frame times, arbitration, compute
  latency, the driver's PWM update; docs/rig.md); with ``ideal_timing`` frames arrive at once and the rig
  takes the command at the deadline. Deterministic and as fast as the CPU allows.
- real time: the rig runs its own loop in a thread (:func:`firmware_sim.rig.run_realtime`) and the
  controller runs :func:`hil.timing.run_fixed_rate` on a :class:`RealClock` in the calling thread.
"""

from __future__ import annotations

import contextlib
import math
import os
import sys
import threading
import time
import uuid
from collections import deque
from collections.abc import Callable, Iterator
from dataclasses import dataclass, field
from typing import Any

import can
import numpy as np

from firmware_sim.bus_timing import BusSchedule, QueuedIO, frame_bits, next_update
from firmware_sim.faults import Fault
from firmware_sim.rig import Rig, run_realtime
from hil import params as params_mod
from hil.app.outcome import (
    INTERRUPTED_ENDS,
    controller_outcome,
    describe_end,
    end_reason,
    is_balanced,
    swing_summary,
)
from hil.control.angles import wrap_angle
from hil.control.controller import Controller, Supervision
from hil.control.design import Design
from hil.control.swingup import SwingUp
from hil.node.control_node import ControlNode
from hil.node.rig_io import DROPPED, RigInterface
from hil.node.telemetry import DEFAULT_WINDOW_S, Telemetry
from hil.params import RigParams
from hil.protocol import Codec, default_codec
from hil.timing import LoopTiming, RealClock, SimClock, Tuning, run_fixed_rate, tuned
from hil.transport import BusOptions, FrameIO, open_frame_io


@dataclass
class SimConfig:
    """One simulation run: duration [s], initial angle [rad] and position [m], loop rate [Hz], ..."""

    duration: float = 5.0
    theta0: float = 0.2
    theta_dot0: float = 0.0  # initial pendulum rate [rad/s]
    x0: float = 0.0
    rate: float = 1000.0
    lockstep: bool = True
    seed: int = 0
    disturbance: float = 0.0
    trace: str | None = None
    spin: float = 0.0
    single_core: bool = True
    inject: Callable[[int, float], list[can.Message]] | None = None  # lock-step: foreign frames per cycle
    faults: list[Fault] = field(default_factory=list)
    hold: str = "off"  # the rig's simulated assistant (firmware_sim.rig.Rig)
    recover: bool = False  # the controller re-arms after stale data or a limit
    switch_interval: float | None = None  # real time: the GIL hand-off [s] (None: RIG_THREAD_SWITCH_INTERVAL_S)
    ideal_timing: bool = False  # lock-step: frames arrive at once and commands act at once (no bus timing)
    rig_params: RigParams | None = None  # the simulated rig when it differs from the design's parameters
    telemetry: str | None = None  # the telemetry file, streamed as the run goes (None: only the window)
    window_s: float = DEFAULT_WINDOW_S  # run time kept in memory for the plot [s]
    status: bool = False  # a progress line on stderr every PROGRESS_PERIOD_S of wall time
    swing_up: bool = False  # the controller swings the pendulum up from hanging (docs/swing-up.md)


@dataclass
class SimResult:
    """What a run produced: the controller node (telemetry inside), the rig, loop timing, summary."""

    node: ControlNode
    rig: Rig
    timing: LoopTiming
    summary: dict[str, Any]


def _trace_writer(path: str | None, bus: BusOptions, now: Callable[[], float]) -> tuple[FrameIO | None, Any]:
    """A listening bus and a python-can logger for ``--trace``; the logger writes the tap's raw frames."""
    if path is None:
        return None, None
    tap = open_frame_io(bus, now)
    return tap, can.Logger(path)


def _rig_params(p: RigParams, cfg: SimConfig) -> RigParams:
    """The simulated rig's parameters: ``cfg.rig_params`` when the rig differs from the design's."""
    return cfg.rig_params if cfg.rig_params is not None else p


class _LockstepBus:
    """Lock-step timing (:mod:`firmware_sim.bus_timing`): every frame crosses the modelled bus.

    The rig's, the controller's and the foreign sender's frames wait in one :class:`BusSchedule` and go
    to python-can's bus when their last bit has crossed it; the rig takes frames at its driver's next PWM
    update after they arrived (``driver.update_period``). The encoder samples ``lead`` [s] before each
    control deadline (the worst-case time of an EncoderSample frame: the controller is phase-locked to
    the encoder as ``hil run`` is, and reads the sample at the deadline when nothing held it up); the
    controller's frames are handed over ``control.compute_latency`` after its read.
    """

    def __init__(self, rp: RigParams, codec: Codec, rig_io: FrameIO, ctl_io: FrameIO, foreign: FrameIO | None,
                 t0: float) -> None:
        self.sched = BusSchedule(rp.bus.bitrate, t0=t0, load=rp.bus.load, load_id=rp.bus.load_id)
        self.t0 = t0
        self.pwm = rp.driver.update_period
        self.latency = rp.control.compute_latency
        self.polls: deque[float] = deque()  # the PWM updates at which the rig takes what has arrived
        self.rig_tx = QueuedIO(rig_io, self.sched)
        self.ctl_tx = QueuedIO(ctl_io, self.sched, arrived=self._arrived_for_rig)
        self.foreign_tx = QueuedIO(foreign, self.sched, arrived=self._arrived_for_rig) if foreign is not None else None
        self.lead = frame_bits(codec.frame_id("EncoderSample"), bytes(8), worst_case=True) / rp.bus.bitrate
        self.rig: Rig | None = None

    def attach(self, rig: Rig) -> None:
        """Take ``rig`` (built on :attr:`rig_tx`) into the schedule: its encoder samples ``lead`` early."""
        self.rig = rig
        rig.encoder_node.sample_due.restart(self.t0 - self.lead)
        rig.reschedule()

    def _arrived_for_rig(self, t: float) -> None:
        when = next_update(t, self.t0, self.pwm)
        if not self.polls or self.polls[-1] != when:
            self.polls.append(when)

    def run_until(self, t: float) -> None:
        """Everything up to ``t``: the rig's sends, frames crossing the bus, the rig taking its frames.

        On a tie the rig's sends come first (they take part in the arbitration at that instant); a frame
        that would start exactly at ``t`` waits for the controller's frames handed over at ``t``.
        """
        rig, sched, polls, rig_tx, inf = self.rig, self.sched, self.polls, self.rig_tx, math.inf
        assert rig is not None
        end = t + 1e-12
        tr = rig.due  # changes only when the rig ticks
        while True:
            tb = sched.next_t
            tp = polls[0] if polls else inf
            if tr <= end and tr <= tb and tr <= tp:
                rig_tx.t = tr
                rig.tick(tr)
                tr = rig.due
            elif tb <= tp and (tb < t or (tb <= end and sched.busy)):
                sched.step()
            elif tp <= end:
                polls.popleft()
                rig.poll(tp)
            else:
                return

    def flush(self) -> None:
        """Deliver every frame of ours still queued (the safe stop at the end), and let the rig take them."""
        sched, polls, rig = self.sched, self.polls, self.rig
        assert rig is not None
        while sched.waiting() or polls:
            tb = sched.next_event() if sched.waiting() else math.inf
            if polls and polls[0] <= tb:
                rig.poll(polls.popleft())
            else:
                sched.step()


def _log_tap(tap: FrameIO, logger: Any, t: float | None) -> None:
    """Every frame the ``--trace`` tap holds to its logger, stamped ``t`` [s] (lock-step: the simulated
    time of the cycle) or, with None, keeping the bus's own stamps (real time)."""
    while (m := tap.bus.recv(0)) is not None:
        if t is not None:
            m.timestamp = t
        logger.on_message_received(m)


def run_sim(p: RigParams, design: Design, cfg: SimConfig, *,
            should_stop: Callable[[], bool | str] | None = None) -> SimResult:
    """Run rig + controller for ``cfg.duration`` seconds; returns telemetry, counters and a summary.

    ``p`` is what the controller believes (supervision limits, calibration); the rig is ``cfg.rig_params``
    when set (a mismatch between design and rig), else ``p`` too. ``should_stop()`` ends the run early
    when true; a string (a signal's name) is then the stop's reason.
    """
    codec = default_codec()
    channel = f"hil-sim-{uuid.uuid4().hex[:12]}"
    clock = SimClock() if cfg.lockstep else RealClock(spin=cfg.spin)
    bus = BusOptions.simulated(channel, lockstep=cfg.lockstep)
    rp = _rig_params(p, cfg)
    # in real time both sides use the bus's own receive stamps (a frame's age is then real)
    ctl_io = open_frame_io(bus, clock.now, backend_stamps=not cfg.lockstep)
    rig_io = open_frame_io(bus, clock.now, backend_stamps=not cfg.lockstep)
    tap, logger = _trace_writer(cfg.trace, bus, clock.now)
    foreign = open_frame_io(bus, clock.now) if cfg.inject is not None else None
    t0 = clock.now()
    timed = _LockstepBus(rp, codec, rig_io, ctl_io, foreign, t0) if cfg.lockstep and not cfg.ideal_timing else None
    rig = Rig(rp, timed.rig_tx if timed is not None else rig_io, codec=codec, theta0=cfg.theta0, x0=cfg.x0,
              disturbance_std=cfg.disturbance, seed=cfg.seed, t0=t0, faults=cfg.faults, hold=cfg.hold)
    rig.plant.s.theta_dot = cfg.theta_dot0
    if timed is not None:
        timed.attach(rig)
    ctl_side: Any = timed.ctl_tx if timed is not None else ctl_io
    foreign_side: Any = timed.foreign_tx if timed is not None else foreign
    period = 1.0 / cfg.rate
    telemetry = Telemetry.open(cfg.telemetry, period=period, window_s=cfg.window_s, truth=True)
    node = ControlNode(RigInterface(ctl_side, codec, p.encoders),
                       Controller(design, Supervision.from_params(p), recover=cfg.recover,
                                  swing=SwingUp.from_params(p) if cfg.swing_up else None),
                       simulated_time=cfg.lockstep, telemetry=telemetry)
    add_truth = telemetry.add_truth
    stop_requested = should_stop or (lambda: False)
    progress = progress_line(cfg.duration, sys.stderr) if cfg.status else None
    wall0 = time.perf_counter()
    try:
        if cfg.lockstep and timed is not None:
            ctl_tx = timed.ctl_tx
            latency = timed.latency

            def cycle(k: int, t: float) -> bool:
                if progress is not None and k % 1000 == 0:
                    progress(t - t0)
                # the rig, the bus and the driver's PWM updates up to this deadline, then the controller
                timed.run_until(t)
                rig.advance_to(t)
                if foreign_side is not None:
                    foreign_side.t = t
                    for msg in cfg.inject(k, t):
                        foreign_side.send_message(msg)
                ctl_tx.t = t + latency
                node.cycle(t, period)
                add_truth(rig.plant.s.mech, rig.driver.output(rig.plant.s.at_stop))
                if tap is not None:
                    _log_tap(tap, logger, t)
                return True

            timing = run_fixed_rate(clock, period, cycle, duration=cfg.duration, t0=t0, should_stop=stop_requested,
                                    keep=False)
            node.ctl.stop(end_reason(stop_requested()))
        elif cfg.lockstep:

            def cycle(k: int, t: float) -> bool:
                if progress is not None and k % 1000 == 0:
                    progress(t - t0)
                # the rig's events up to this deadline (the command of the last cycle was taken then)
                while (due := rig.due) <= t + 1e-12:
                    rig.tick(due)
                rig.advance_to(t)
                if foreign is not None:
                    for msg in cfg.inject(k, t):
                        foreign.send_message(msg)
                    rig.poll(t)
                node.cycle(t, period)
                rig.poll(t)  # the command acts from now
                add_truth(rig.plant.s.mech, rig.driver.output(rig.plant.s.at_stop))
                if tap is not None:
                    _log_tap(tap, logger, t)
                return True

            timing = run_fixed_rate(clock, period, cycle, duration=cfg.duration, t0=t0, should_stop=stop_requested,
                                    keep=False)
            node.ctl.stop(end_reason(stop_requested()))
        else:
            # Real time, in one process: both threads on one core. The GIL lets only one run at a time
            # anyway; on one core a stall of the (virtual) CPU freezes rig and controller together,
            # where on two the rig could freeze alone and the controller would rightly see stale data.
            one_core = cfg.single_core and hasattr(os, "sched_getaffinity")
            pin = Tuning(cpus=(max(os.sched_getaffinity(0)),)) if one_core else Tuning()
            notifier = can.Notifier(tap.bus, [logger]) if tap is not None else None

            def cycle(k: int, t: float) -> bool:
                if progress is not None and k % 1000 == 0:
                    progress(t - t0)
                node.cycle(clock.now(), period)
                s = rig.plant.s
                add_truth((s.theta, s.theta_dot, s.x, s.x_dot), rig.driver.output(s.at_stop))
                return True

            try:
                # the rig thread inherits the pinning
                with tuned(pin), rig_in_thread(rig, clock, node, switch_interval=cfg.switch_interval):
                    timing = run_fixed_rate(clock, period, cycle, duration=cfg.duration, t0=clock.now() + 0.01,
                                            should_stop=stop_requested, keep=False)
                    node.ctl.stop(end_reason(stop_requested()))
            finally:
                if notifier is not None:
                    notifier.stop()
        if timed is not None:
            now = clock.now()
            ctl_tx.t = now + latency
            node.safe_stop(now, "end of run")
            # what was still on the wire at the end arrives; the controller takes it in as it does
            # every frame (counted), the rig at its PWM updates
            timed.flush()
            node.rig.read(now)
        elif cfg.lockstep:
            node.safe_stop(clock.now(), "end of run")
            rig.poll(clock.now())
    finally:
        telemetry.close()
        if logger is not None:
            # what the tap still holds: in lock-step everything since the last cycle, in real time what
            # came after the notifier's last read (a safe-stop frame at the very end)
            if tap is not None:
                _log_tap(tap, logger, clock.now() if cfg.lockstep else None)
            logger.stop()
        for io in (ctl_io, rig_io, tap, foreign):
            if io is not None:
                io.shutdown()
    wall = time.perf_counter() - wall0
    summary = summarize(node, rig, timing, sim_seconds=timing.cycles * period, wall_seconds=wall, rate=cfg.rate)
    summary["timing_model"] = timing_model(rp, cfg, timed)
    summary["sensor_to_actuator_delay_us"] = delay_summary(rig.command_delays)
    summary["rig_differences"] = params_mod.differences(p, rp)
    if cfg.swing_up:
        summary["swing_up"] = swing_summary(node.ctl, t0)
    return SimResult(node=node, rig=rig, timing=timing, summary=summary)


PROGRESS_PERIOD_S = 5.0  # wall time between progress lines [s]


def progress_line(duration: float, stream: Any) -> Callable[[float], None]:
    """A function of the simulated time [s] that prints "hil sim: 120 of 3600 s simulated (7.9x real time)"
    on ``stream`` every :data:`PROGRESS_PERIOD_S` of wall time."""
    wall0 = time.monotonic()
    next_at = [wall0 + PROGRESS_PERIOD_S]

    def say(sim_t: float) -> None:
        now = time.monotonic()
        if now >= next_at[0]:
            next_at[0] = now + PROGRESS_PERIOD_S
            print(f"hil sim: {sim_t:.0f} of {duration:g} s simulated ({sim_t / (now - wall0):.1f}x real time)",
                  file=stream, flush=True)

    return say


# The GIL hand-off interval while the rig runs in a thread beside the controller [s]. CPython's 5 ms
# default lets one thread keep the GIL that long when the other wants it (a loop catching up after a
# stall, the rig integrating through one): the rig then sends nothing for several control periods and
# the controller rightly stops on stale data. Measured on this machine at a noisy hour, 10 s runs of
# hil sim at 1 kHz: balanced 8 of 10 with 5 ms, 10 of 10 with 0.2 ms, with fewer deadline misses.
RIG_THREAD_SWITCH_INTERVAL_S = 2e-4


@contextlib.contextmanager
def rig_in_thread(rig: Rig, clock: Any, node: ControlNode, *,
                  switch_interval: float | None = None) -> Iterator[threading.Thread]:
    """The rig's real-time loop in a thread for the ``with`` block, with the GIL handed over every
    ``switch_interval`` [s] (default :data:`RIG_THREAD_SWITCH_INTERVAL_S`); at its end, however it ends, the
    controller safe-stops, the rig gets 20 ms to take the 0 V command, its thread is stopped and the
    interval restored."""
    done = threading.Event()
    thread = threading.Thread(target=run_realtime, args=(rig, clock), kwargs={"should_stop": done.is_set},
                              daemon=True, name="rig")
    saved = sys.getswitchinterval()
    sys.setswitchinterval(RIG_THREAD_SWITCH_INTERVAL_S if switch_interval is None else switch_interval)
    thread.start()
    try:
        yield thread
    finally:
        node.safe_stop(clock.now(), "end of run")
        time.sleep(0.02)
        done.set()
        thread.join(timeout=2.0)
        sys.setswitchinterval(saved)


def timing_model(rp: RigParams, cfg: SimConfig, timed: _LockstepBus | None) -> dict[str, Any]:
    """What the run's timing was: ``ideal`` (lock-step, zero delay), ``bus`` (lock-step over the modelled
    bus, with its figures and the share of the bus time frames took) or ``real time``."""
    if timed is None:
        return {"kind": "ideal" if cfg.lockstep else "real time"}
    sched = timed.sched
    span = sched.idle_since - timed.t0 + timed.lead
    return {"kind": "bus", "bitrate_bit_s": rp.bus.bitrate, "foreign_load": rp.bus.load,
            "foreign_load_id": rp.bus.load_id, "compute_latency_s": rp.control.compute_latency,
            "pwm_update_period_s": rp.driver.update_period, "sample_lead_s": timed.lead,
            "frames_on_wire": sched.sent, "foreign_frames_on_wire": sched.foreign_sent,
            "bus_busy_fraction": sched.busy_time / span if span > 0 else 0.0}


def delay_summary(delays: list[float]) -> dict[str, float | int]:
    """p50 and max [us] of the sensor-to-actuator delays [s] (from the encoder sample's instant to the
    driver taking the command that answers it), and how many commands they cover."""
    if not delays:
        return {"p50": math.nan, "max": math.nan, "commands": 0}
    v = np.asarray(delays)
    return {"p50": float(np.percentile(v, 50) * 1e6), "max": float(v.max() * 1e6), "commands": int(v.size)}


def frame_counts(node: ControlNode, rig: Rig) -> dict[str, Any]:
    """Frames sent, received and dropped per kind, on both sides."""
    rig_stats = rig.stats()
    rx = dict(node.rig.rx)
    dropped_ctl = {k: v for k, v in rx.items() if k in DROPPED}
    if node.ctl.gate.rejected:
        dropped_ctl["implausible"] = node.ctl.gate.rejected
    if node.ctl.gated:
        dropped_ctl["innovation_gate"] = node.ctl.gated
    dropped_rig = {k: v for k, v in rig_stats["received"].items() if k not in ("ok", "ignored")}
    return {
        "controller": {"sent": dict(node.rig.tx), "received": rx, "dropped": dropped_ctl,
                       "samples_lost_by_counter": node.rig.sample_counter.lost},
        "rig": {"sent": rig_stats["sent"], "received": rig_stats["received"], "dropped": dropped_rig,
                "driver": rig_stats["driver"], "faults_injected": rig_stats["faults_injected"]},
    }


def _reversals_per_s(v: np.ndarray, t: np.ndarray) -> float | None:
    """How often [1/s] the command ``v`` [V] changes sign (chatter), zeros skipped; None for no span."""
    if t.size < 2 or t[-1] <= t[0]:
        return None
    s = np.sign(v[v != 0])
    return float(np.count_nonzero(np.diff(s))) / float(t[-1] - t[0])


def second_half(node: ControlNode, t_first: float) -> dict[str, Any]:
    """Over the run's second half (the cart has settled too), as far as the telemetry window holds it: max
    |theta| [rad] and the cart's peak-to-peak [m] (the rig's truth), the command's sign reversals per second,
    and ``from_s``, where the figures start (s from the start of the run)."""
    tel = node.telemetry.array()
    if not tel["t"].size:
        return {"max_abs_theta_rad": None, "cart_peak_to_peak_m": None, "voltage_reversals_per_s": None,
                "from_s": None}
    t = tel["t"] - t_first
    late = t >= t[-1] / 2
    theta = np.array([wrap_angle(v) for v in tel["theta_true"][late]]) if "theta_true" in tel else \
        tel["theta_est"][late]
    x = tel["x_true"][late] if "x_true" in tel else tel["x_est"][late]
    return {"max_abs_theta_rad": float(np.max(np.abs(theta))) if theta.size else None,
            "cart_peak_to_peak_m": float(np.ptp(x)) if x.size else None,
            "voltage_reversals_per_s": _reversals_per_s(tel["voltage"][late], t[late]),
            "from_s": float(t[late][0]) if late.any() else None}


def summarize(node: ControlNode, rig: Rig, timing: LoopTiming, *, sim_seconds: float, wall_seconds: float,
              rate: float) -> dict[str, Any]:
    """The run's summary (what ``hil sim --json`` prints), from the telemetry's running statistics: every
    figure covers the whole run, however long (the angle and position are the rig's truth); ``second_half``
    covers the second half of the run as far as the telemetry window holds it (all of it for runs up to
    twice the window)."""
    st = node.telemetry.stats
    ctl = controller_outcome(node.ctl, st.t_first if st.rows else 0.0)
    impacts = rig.plant.s.impacts
    summary = {
        "balanced": is_balanced(node.ctl, st.final_theta, end_stop_impacts=impacts, clean_ends=INTERRUPTED_ENDS),
        "final_mode": ctl["final_mode"],
        "reason": ctl["reason"],
        "settle_time_s": st.settle_time(),
        "max_abs_theta_rad": st.max_abs_theta,
        "second_half": second_half(node, st.t_first if st.rows else 0.0),
        "max_abs_x_m": st.max_abs_x,
        "final_theta_rad": st.final_theta,
        "final_x_m": st.final_x,
        "max_abs_voltage_v": st.max_abs_voltage,
        "voltage_limit_v": node.ctl.sup.v_limit,
        "end_stop_impacts": impacts,
        "faults": ctl["faults"],
        "recoveries": ctl["recoveries"],
        "host_stalls": {"count": len(rig.stalls), "max_s": max(rig.stalls, default=0.0)},
        "cycles": timing.cycles,
        "rate_hz": rate,
        "deadline_misses": timing.misses,
        "skipped_cycles": timing.skipped,
        "frames": frame_counts(node, rig),
        "compute_us": st.compute.percentiles_us(),
        "estimate_rms_error": st.estimate_rms_error(),
        "sim_seconds": sim_seconds,
        "wall_seconds": wall_seconds,
        "realtime_factor": sim_seconds / wall_seconds if wall_seconds > 0 else math.inf,
    }
    summary["outcome"] = describe_end(summary, node.ctl, st)
    return summary
