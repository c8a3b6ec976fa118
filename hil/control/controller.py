"""One control cycle and the controller's state machine. Pure logic: no bus, no sleeping, no wall clock.

``Controller.update(t, dt, reading) -> Command`` takes what the hardware interface read and returns
what it must write. States:

    IDLE       bus up, no encoder data yet: 0 V, disabled
    ARMED      data fresh, waiting for |theta| < catch angle and |x| < x_max for catch_dwell, and (theta,
               theta_dot) inside the design's catch region when it has one: 0 V, disabled
    SWING_UP   (only with a ``SwingUp``) pumping energy from hanging: the full-circle observer runs on
               every sample, u = the energy law's voltage clamped to limits.swing_voltage, enabled; hands
               over to BALANCING inside the catch region (angle and rate) after catch_dwell with the
               Kalman filter seeded from the observer; a fall from BALANCING comes back here up to
               ``attempts`` catches; the swing's time, travel and energy limits are faults
    BALANCING  u = -K x_hat plus the friction compensation, clamped to the driver limit, enabled
    STOPPED    asked to stop (end of run, SIGINT/SIGTERM): 0 V, disabled
    FAULT      a limit, stale data, a driver fault, bus errors or a foreign command: 0 V, disabled

Disabled commands (``enable=False``) are sent in every state but BALANCING: they feed the driver's
watchdog and re-arm it, so a later ``enable=True`` is obeyed.
"""

from __future__ import annotations

import enum
import math
from collections.abc import Callable
from dataclasses import dataclass

import numpy as np

from hil.control.design import Design
from hil.control.estimator import StateEstimator
from hil.control.interfaces import Command, Reading
from hil.control.monitor import InnovationMonitor, SampleGate
from hil.control.swingup import SwingObserver, SwingUp, TargetSearch
from hil.params import RigParams


def _no_timer() -> float:
    """The timer of an untimed update: every stage takes 0 s."""
    return 0.0


class Mode(enum.IntEnum):
    """Controller states (values match the heartbeat's NodeState where they overlap)."""

    IDLE = 1
    ARMED = 2
    BALANCING = 3
    STOPPED = 4
    FAULT = 5
    SWING_UP = 6  # the heartbeat says ACTIVE: the motor is driven


# the modes as module constants: the hot path compares against them every cycle (a global, not a class lookup)
_IDLE, _ARMED, _BALANCING, _STOPPED, _FAULT, _SWING_UP = (Mode.IDLE, Mode.ARMED, Mode.BALANCING, Mode.STOPPED,
                                                          Mode.FAULT, Mode.SWING_UP)
_HALTED = (Mode.FAULT, Mode.STOPPED)  # supervision has nothing to check


@dataclass(frozen=True)
class Supervision:
    """Supervision settings [rad, m, s]; ``max_bus_errors`` per run before a safe stop."""

    theta_max: float
    x_max: float
    catch_angle: float
    stale_time: float
    v_limit: float
    max_bus_errors: int = 10
    max_tx_failures: int = 3
    recover_holdoff: float = 0.2
    stale_cycles: int = 5
    catch_dwell: float = 0.02
    max_theta_rate: float = 30.0
    max_x_rate: float = 5.0
    theta_margin: float = 0.01
    x_margin: float = 0.001
    stuck_window: float = 0.1
    innovation_gate: float = 10.0  # innovation standard deviations
    max_gated_in_row: int = 3
    hold_force: float = math.inf  # [N] a cart pushed harder than this that shows no count: stuck encoder
    force_per_volt: float = 0.0  # [N/V] the drive's force on a resting cart per volt
    # the design's rig has no dry friction and nothing compensates an unknown force on the cart: a standstill
    # is a frozen reading. With the disturbance observer (the default) the design allows for forces it does
    # not know, such as a real rig's unmeasured friction, which holds a live cart still: no fixed-point rule.
    frictionless: bool = True

    @classmethod
    def from_params(cls, p: RigParams) -> Supervision:
        """Supervision from the rig's limits, driver, drive and encoders.

        The plausible rates are twice the physical bounds: the pendulum's speed after falling from
        upright to hanging (energy 2 m g l into J + m l^2) and the cart's no-load speed at the voltage
        limit (drive force balanced by friction and back-EMF). The margins are three counts. The hold
        force is ``limits.hold_force``, or 1.5 times the design's own breakaway force when that is more.
        """
        lim, cp, d, enc = p.limits, p.cartpole, p.drive, p.encoders
        omega_max = math.sqrt(4.0 * cp.m * cp.g * cp.l / (cp.J + cp.m * cp.l**2))
        v_max = p.driver.v_limit * d.force_per_volt / (cp.b + d.back_emf_damping)
        return cls(theta_max=lim.theta_max, x_max=lim.x_max, catch_angle=lim.catch_angle,
                   stale_time=lim.stale_time, v_limit=p.driver.v_limit, max_theta_rate=2.0 * omega_max,
                   max_x_rate=2.0 * v_max, theta_margin=3 * enc.pend_rad_per_count, x_margin=3 * enc.cart_m_per_count,
                   hold_force=max(lim.hold_force, 1.5 * cp.breakaway), force_per_volt=d.force_per_volt,
                   frictionless=cp.breakaway == 0 and cp.pivot_coulomb == 0 and p.control.friction == "none")


def catch_excursion_rows(design: Design, horizon: float = 2.0, every: float = 0.01) -> np.ndarray:
    """Rows r_j with r_j . s the cart position [m] ``j * every`` seconds after the LQR takes over at state s
    (theta, theta_dot, x, x_dot), for ``horizon`` seconds: the closed loop Ad - Bd K, linear, unclamped."""
    a_cl = np.asarray(design.Ad) - np.asarray(design.Bd).reshape(4, -1) @ np.asarray(design.K_d).reshape(-1, 4)
    step = np.linalg.matrix_power(a_cl, max(1, round(every / design.dt)))
    rows, m = [], np.eye(4)
    for _ in range(max(1, round(horizon / every))):
        m = step @ m
        rows.append(m[2].copy())
    return np.array(rows)


class Controller:
    """LQR on a Kalman estimate, with the supervision state machine."""

    def __init__(self, design: Design, supervision: Supervision, *, auto_arm: bool = True,
                 recover: bool = False, swing: SwingUp | None = None) -> None:
        if design.model.input != "voltage":
            raise ValueError(f"the controller drives a motor: it needs a voltage-input design, not "
                             f"{design.model.input}")
        self.design = design
        self.sup = supervision
        self.K = np.asarray(design.K_d, dtype=float).ravel()
        self.k = tuple(float(v) for v in self.K)
        self.estimator = StateEstimator(design)
        self.mode = Mode.IDLE
        self.auto_arm = auto_arm
        self.reason = ""
        self.fault_time: float | None = None
        self.balance_start: float | None = None
        self.u = 0.0
        self.bus_errors = 0
        self.recover = recover
        self.recoveries = 0
        self.fault_kind = ""
        self.faults: list[tuple[float, str]] = []  # every fault of the run: (time, reason)
        self.last_sample_ref = 0
        self.cycles_without_sample = 0
        self.in_catch_since: float | None = None
        # the design's catch region bounds the angle when it has one; else limits.catch_angle
        self.catch_angle = design.catch.max_angle if design.catch is not None else supervision.catch_angle
        self.gate = SampleGate(supervision.max_theta_rate, supervision.max_x_rate, supervision.theta_margin,
                               supervision.x_margin)
        # a rig without dry friction is never at rest upright: there "nothing moves at all" is a frozen encoder
        self.innovations = InnovationMonitor(block=max(10, round(supervision.stuck_window / design.dt)),
                                             theta_count=supervision.theta_margin / 3,
                                             x_count=supervision.x_margin / 3, hold_force=supervision.hold_force,
                                             min_frozen=max(2, round(0.02 / design.dt)),
                                             fixed_point=supervision.frictionless)
        self._stuck = False
        self.last_good_time: float | None = None
        self.sample_ok = False
        self.gated = 0
        self._gated_in_row = 0
        self._last_t: float | None = None  # the last cycle's time (catch_up)
        self._prev_cycle_t: float | None = None  # the last cycle's time (supervise)
        self._resync = False  # set by catch_up: take the next sample without the innovation gate
        self.stage_times = (0.0, 0.0)  # the last timed update's (estimate + supervise, control + predict) [s]
        self.stage_end = 0.0  # the timer's reading at the end of the last timed update [s]
        self.swing = swing.at_period(design.dt) if swing is not None else None
        self.observer = SwingObserver(design.dt, swing.bandwidth) if swing is not None else None
        self.swing_start: float | None = None  # the first swing-up start [s]
        self.swing_starts: list[float] = []  # every entry into SWING_UP [s]
        self.attempts: list[list] = []  # each catch: [time [s], outcome: "balancing" | "fell" | "lost"]
        self.swing_peak_x = 0.0  # the largest |x| [m] while swinging
        # the target energy's search between visits to the upper half (each pass over the top not caught,
        # each turn back short of upright after one): hil.control.swingup.TargetSearch
        self.target = TargetSearch(self.swing.tuning.e0_margin) if self.swing is not None else None
        self.swing_misses = 0  # passes over the top while swinging that were not caught
        self._swing_side = 0  # the side of upright this visit of the upper half came up on (0: in the lower half)
        self._visit_judged = False  # this visit has been counted (a pass or a turn)
        self._visit_peak = 0.0  # the largest energy above upright in this visit [fraction of 2 m g l]
        self._obs_time: float | None = None  # the observer's last sample time [s]
        self._catch_rows = catch_excursion_rows(design) if swing is not None else np.zeros((0, 4))

    # -- transitions -----------------------------------------------------------------------------
    def arm(self) -> None:
        """Allow catching: IDLE -> ARMED once data are fresh."""
        self.auto_arm = True

    def stop(self, reason: str = "stop requested") -> None:
        """Safe stop on request (not a fault)."""
        if self.mode not in (Mode.FAULT, Mode.STOPPED):
            self.mode = Mode.STOPPED
            self.reason = reason

    def _fault(self, t: float, reason: str, kind: str = "latched") -> None:
        """Enter FAULT. ``kind``: ``stale`` and ``limit`` faults may recover (``recover=True``)."""
        if self.mode != Mode.FAULT:
            self.mode = Mode.FAULT
            self.reason = reason
            self.fault_time = t
            self.fault_kind = kind
            self.faults.append((t, reason))

    def _try_recover(self, t: float) -> None:
        """FAULT -> ARMED when recovery is on, the fault was stale data or a limit, and data are fresh again."""
        if not (self.recover and self.fault_kind in ("stale", "limit") and self.sample_ok):
            return
        if self.fault_time is not None and t - self.fault_time < self.sup.recover_holdoff:
            return
        self.mode = Mode.ARMED
        self.reason = ""
        self.recoveries += 1
        self.in_catch_since = None
        self.balance_start = None
        self.gate.reset()
        self.innovations.reset()
        self.estimator.initialised = False  # the next accepted sample restarts the filter

    # -- one cycle -------------------------------------------------------------------------------
    def supervise(self, t: float, r: Reading) -> None:
        """Check limits, freshness, driver and bus; move the state machine. Pure bookkeeping."""
        self.bus_errors += r.bus_errors
        if self.mode == _FAULT:
            self._try_recover(t)
        mode, sup = self.mode, self.sup
        if mode in _HALTED:
            return
        if r.bus_off:
            self._fault(t, f"bus-off ({r.bus_error_text})")
            return
        if r.tx_failures_in_row >= sup.max_tx_failures:
            self._fault(t, f"cannot send on the bus ({r.tx_failures_in_row} commands in a row failed; "
                           f"{r.tx_error_text or 'no error text'})")
            return
        if r.foreign_commands:
            self._fault(t, f"foreign node sending on the motor command ID ({r.foreign_commands} frames)")
            return
        if self.bus_errors > sup.max_bus_errors:
            self._fault(t, f"bus errors ({self.bus_errors}; last: {r.bus_error_text or 'error frames'})")
            return
        # stale: no new sample for stale_time AND for stale_cycles cycles actually run. The second
        # condition keeps a stall of this process (cycles not run) from passing for a dead encoder.
        # a cycle counts as waited for a sample only if it came at least half a period after the last one:
        # cycles a late loop runs back to back to catch up gave the sender no time to send
        prev = self._prev_cycle_t
        self._prev_cycle_t = t
        if self.sample_ok:
            self.cycles_without_sample = 0
        elif prev is None or t - prev >= 0.5 * self.design.dt:  # waited
            self.cycles_without_sample += 1
        last_good = self.last_good_time
        fresh = last_good is not None and (
            t - last_good <= sup.stale_time or self.cycles_without_sample < sup.stale_cycles)
        if mode == _IDLE:
            if fresh and self.auto_arm:
                self.mode = Mode.ARMED
            return
        if not fresh:
            age = math.inf if last_good is None else t - last_good
            self._fault(t, f"encoder data stale ({age * 1e3:.1f} ms > {sup.stale_time * 1e3:.0f} ms)", "stale")
            return
        if (mode == _SWING_UP or (mode == _ARMED and self.swing is not None)) and self._supervise_swing(t, r):
            return
        theta, theta_dot, x, _ = self.estimator.state
        if self.mode == _ARMED:
            # Outside the catch angle the linear filter means nothing: restart it from each sample.
            # Inside, let it run catch_dwell seconds (velocities converge) before taking over, and take over
            # only inside the design's catch region (angle and rate) when it has one.
            if self.sample_ok and (abs(r.theta) >= self.catch_angle or abs(r.x) >= self.sup.x_max):
                self.estimator.reset(r.theta, r.x)
                self.in_catch_since = None
                self.innovations.reset()
            elif self.sample_ok and self.in_catch_since is None:
                self.in_catch_since = t
            region = self.design.catch
            if self.in_catch_since is not None and t - self.in_catch_since >= self.sup.catch_dwell - 1e-9 \
                    and abs(theta) < self.catch_angle and abs(x) < self.sup.x_max \
                    and (region is None or region.inside(theta, theta_dot)):
                self.mode = Mode.BALANCING
                self.balance_start = t
            return
        # BALANCING
        if self._stuck:
            self._fault(t, f"encoder stuck: {self.innovations.last_reason}")
            return
        if self.sample_ok:
            theta, x = r.theta, r.x
        status = r.status
        if -sup.theta_max <= theta <= sup.theta_max and -sup.x_max <= x <= sup.x_max and \
                (status is None or not (status.fault_latched or status.watchdog_tripped)):
            return  # nothing is wrong: the checks below, inside out (a NaN angle or position goes on to them)
        if abs(theta) > sup.theta_max and self.swing is not None:
            self._fell(t, f"fell: |theta| = {abs(theta):.3f} rad > {sup.theta_max} rad")
        elif abs(theta) > sup.theta_max:
            self._fault(t, f"angle limit: |theta| = {abs(theta):.3f} rad > {sup.theta_max} rad", "limit")
        elif abs(x) > sup.x_max:
            self._fault(t, f"cart limit: |x| = {abs(x):.3f} m > {sup.x_max} m", "limit")
        elif status is not None and (status.fault_latched or status.watchdog_tripped) and \
                self.balance_start is not None and r.status_time is not None and r.status_time > self.balance_start:
            self._fault(t, "motor driver reports " + ("a fault" if r.status.fault_latched else "a watchdog trip"))

    # -- swing-up ----------------------------------------------------------------------------------
    def _start_swing(self, t: float) -> None:
        """Enter SWING_UP (the observer keeps running: it is updated on every sample in every mode)."""
        self.mode = Mode.SWING_UP
        self.in_catch_since = None
        self._swing_side = 0
        if self.swing_start is None:
            self.swing_start = t
        self.swing_starts.append(t)

    def _fell(self, t: float, why: str) -> None:
        """A fall while balancing after a swing-up: back to SWING_UP, or a safe stop after the last attempt."""
        if self.attempts and self.attempts[-1][1] == "balancing":
            self.attempts[-1][1] = "fell"
        assert self.swing is not None
        if len(self.attempts) >= self.swing.attempts:
            self._fault(t, f"swing-up: {len(self.attempts)} catch attempts failed (last: {why})")
            return
        self.balance_start = None
        self._start_swing(t)

    def _in_catch(self, theta: float, theta_dot: float, x: float, x_dot: float) -> bool:
        """(theta from upright, rate) inside the design's catch region, or |theta| < the catch angle and
        |rate| < the swing's catch_rate; the cart inside the swing's travel; and the catch's cart
        excursion as the closed loop's linear model predicts it (:func:`catch_excursion_rows`) within
        ``catch_x_share`` of limits.x_max."""
        assert self.swing is not None
        region = self.design.catch
        inside = region.inside(theta, theta_dot) if region is not None else \
            abs(theta) < self.catch_angle and abs(theta_dot) < self.swing.catch_rate
        if not (inside and abs(theta) < self.catch_angle and abs(x) < self.swing.x_max):
            return False
        peak = float(np.max(np.abs(self._catch_rows @ np.array([theta, theta_dot, x, x_dot]))))
        return peak < self.swing.catch_x_share * self.sup.x_max

    def _supervise_swing(self, t: float, r: Reading) -> bool:
        """ARMED -> SWING_UP when outside the catch region; SWING_UP's limits and hand-over to BALANCING.
        False when ARMED inside the catch region: the ordinary arming decides."""
        sw, obs = self.swing, self.observer
        assert sw is not None and obs is not None
        if not obs.initialised:
            return True
        th, th_dot = obs.theta_upright, obs.theta_dot
        if self.mode == Mode.ARMED:
            if not self._in_catch(th, th_dot, obs.x, obs.x_dot):
                if self.sample_ok:
                    self._start_swing(t)
                return True
            return False
        if r.status is not None and (r.status.fault_latched or r.status.watchdog_tripped) and \
                r.status_time is not None and r.status_time > self.swing_starts[-1]:
            self._fault(t, "motor driver reports " + ("a fault" if r.status.fault_latched else "a watchdog trip"))
            return True
        self.swing_peak_x = max(self.swing_peak_x, abs(obs.x))
        assert self.swing_start is not None
        e = sw.energy_fraction(obs.theta, th_dot)
        self._count_pass(th, th_dot, e)
        if t - self.swing_start > sw.time:
            self._fault(t, f"swing-up time limit: {t - self.swing_start:.2f} s > {sw.time:g} s")
        elif abs(obs.x) > sw.x_max:
            self._fault(t, f"swing-up travel limit: |x| = {abs(obs.x):.3f} m > {sw.x_max:g} m")
        elif e > sw.energy:
            self._fault(t, f"swing-up energy limit: E = {e:.2f} x 2mgl above upright > {sw.energy:g}")
        elif not self._in_catch(th, th_dot, obs.x, obs.x_dot):
            self.in_catch_since = None
        elif self.in_catch_since is None:
            # inside: seed the Kalman filter from the observer; it runs from here on every sample
            self.in_catch_since = t
            self._seed_estimator(th, th_dot, obs.x, obs.x_dot)
        elif t - self.in_catch_since >= self.sup.catch_dwell - 1e-9:
            theta, theta_dot, x, x_dot = self.estimator.state
            if self._in_catch(theta, theta_dot, x, x_dot):
                self.mode = Mode.BALANCING
                self.balance_start = t
                self.attempts.append([t, "balancing"])
                self.innovations.reset()
        return True

    def _count_pass(self, theta: float, theta_dot: float, energy: float) -> None:
        """One visit of the upper half while swinging (theta from upright [rad], rate [rad/s], the energy
        above upright [fraction of 2 m g l]), judged once: a pass over the top (theta changed sign) is a
        missed catch, the pendulum came too fast for the catch region (a long pendulum's catch takes less
        speed than the target's margin gives it); a turn back (moving away from upright on the side it
        came up) after the energy had reached the target came too slow. The target's margin
        follows (:class:`TargetSearch`); the next visit counts once the pendulum has been in the lower half."""
        assert self.swing is not None and self.target is not None
        side = (theta > 0) - (theta < 0) if abs(theta) < 0.5 * math.pi else 0
        if not side:
            self._swing_side = 0
            return
        if self._swing_side == 0:
            self._swing_side, self._visit_judged, self._visit_peak = side, False, energy
            return
        self._visit_peak = max(self._visit_peak, energy)
        if self._visit_judged or self.in_catch_since is not None:  # a catch under way: not a miss yet
            return
        margin = self.target.margin
        if side != self._swing_side:
            self.swing_misses += 1
            margin = self.target.passed_over()
        elif theta_dot * side > 0 and self._visit_peak >= margin:
            margin = self.target.turned_short()
        elif theta_dot * side > 0:  # turned back below the target: the energy is still on its way up
            self._visit_judged = True
            return
        else:
            return
        self.swing = self.swing.with_margin(margin)
        self._visit_judged = True

    def _seed_estimator(self, theta: float, theta_dot: float, x: float, x_dot: float) -> None:
        """Restart the Kalman filter at the observer's state (positions and velocities)."""
        est = self.estimator
        est.reset(theta, x)
        est.kf.x[1, 0], est.kf.x[3, 0] = theta_dot, x_dot
        est.state = (theta, theta_dot, x, x_dot)

    def _observe(self, r: Reading) -> None:
        """The full-circle observer takes an accepted sample (a lost one makes a longer step)."""
        obs = self.observer
        assert obs is not None and r.sample_time is not None
        steps = 1
        if self._obs_time is not None:
            steps = max(1, round((r.sample_time - self._obs_time) / self.design.dt))
        self._obs_time = r.sample_time
        obs.update(r.theta, r.x, steps)

    def _innovation_gate(self, r: Reading, now: float | None) -> bool:
        """False for a sample far outside the filter's prediction once it runs.

        Far outside, per axis: beyond ``innovation_gate`` innovation standard deviations plus the motion
        the estimate makes in one period plus ``theta_margin``/``x_margin``. The period of motion is the
        timing allowance: on a real clock a sample can be a period older or newer than the prediction
        (at 0.5 m/s that is 0.5 mm, thousands of the quantisation-level sigmas). Only
        ``max_gated_in_row`` in a row: a real disturbance keeps disagreeing and is then believed.
        """
        mode = self.mode
        running = mode == _BALANCING or (mode == _ARMED and self.in_catch_since is not None)
        if self._resync and r.sample is not None:
            self._resync = False
            return True
        est = self.estimator
        if not running or not est.initialised:
            return True
        th, th_dot, x, x_dot = est.state
        s_th, s_x = est.innovation_sigma()
        sup = self.sup
        k = sup.innovation_gate
        # timing allowance: a period, plus the sample's age (a frame queued through a stall of this process
        # measures the state of then, not of the prediction's now)
        lag = self.design.dt + (max(0.0, now - r.sample_time) if now is not None and r.sample_time is not None else 0)
        far = abs(r.theta - th) > k * s_th + abs(th_dot) * lag + sup.theta_margin or \
            abs(r.x - x) > k * s_x + abs(x_dot) * lag + sup.x_margin
        if far and self._gated_in_row < sup.max_gated_in_row:
            self._gated_in_row += 1
            self.gated += 1
            return False
        self._gated_in_row = 0
        return True

    def estimate(self, r: Reading, now: float | None = None) -> None:
        """Kalman update with a new plausible sample; a missing or implausible one is a predict-only step.

        Plausible: within the physics bound of the last accepted sample (:class:`SampleGate`) and, while
        balancing, within the innovation gate of the filter's prediction.
        """
        sample, est = r.sample, self.estimator
        if sample is None:  # nothing to judge: a predict-only step
            self.sample_ok = False
            est.skip_update()
            return
        t = r.sample_time if r.sample_time is not None else 0.0
        theta, x = r.theta, r.x
        if self.mode == _BALANCING and est.initialised:
            x_hat = est.state
            self._stuck = self.innovations.add(theta, x, theta - x_hat[0], x - x_hat[2], est.innovation_nis(theta, x),
                                               self.sup.force_per_volt * self.u, est.innovation_sigma())
        self.sample_ok = ok = self._innovation_gate(r, now) and self.gate.accept(t, theta, x)
        if ok and self.observer is not None:
            self._observe(r)
        if ok and self.mode == _SWING_UP and self.in_catch_since is None:
            # swinging far from upright the linear filter means nothing: it is seeded at the catch
            self.last_sample_ref = sample.counter
            self.last_good_time = r.sample_time
        elif ok:
            est.update(theta, x)
            self.last_sample_ref = sample.counter
            self.last_good_time = r.sample_time
        else:
            est.skip_update()

    @property
    def state(self) -> tuple[float, float, float, float]:
        """The estimate the controller acts on: (theta [rad], theta_dot [rad/s], x [m], x_dot [m/s]). While
        swinging that is the full-circle observer's (theta over the full circle, pi hanging), else the
        Kalman filter's (theta wrapped to the nearest upright)."""
        if self.mode == _SWING_UP and self.observer is not None:
            o = self.observer
            return o.theta, o.theta_dot, o.x, o.x_dot
        return self.estimator.state

    def control(self) -> Command:
        """u = -K x_hat, clamped to the driver limit, in BALANCING; the energy law in SWING_UP; 0 V, disabled
        otherwise."""
        mode = self.mode
        if mode == _SWING_UP and self.swing is not None and self.observer is not None:
            o = self.observer
            self.u = self.swing.command(o.theta, o.theta_dot, o.x, o.x_dot)
            return Command(self.u, True, self.last_sample_ref)
        if mode != _BALANCING:
            self.u = 0.0
            return Command(0.0, False, self.last_sample_ref)
        x0, x1, x2, x3 = self.estimator.state
        k0, k1, k2, k3 = self.k
        u = -(k0 * x0 + k1 * x1 + k2 * x2 + k3 * x3) + self.friction_compensation()
        limit = self.sup.v_limit
        u = max(-limit, min(limit, u)) if math.isfinite(u) else 0.0
        self.u = u
        return Command(u, True, self.last_sample_ref)

    def friction_compensation(self) -> float:
        """The input [V] that cancels the friction the design expects (docs/friction.md).

        ``observer``: minus the estimated force on the cart, as a voltage; ``feedforward``: the Coulomb
        force as a voltage in the direction of the estimated cart velocity, outside the deadband (inside
        it, nothing: the sign of a velocity within its noise would chatter); ``none``: 0.
        """
        d = self.design
        if d.observer is not None:
            return -d.observer.cancel_gain * self.estimator.disturbance
        if d.coulomb_v > 0.0:
            v = self.estimator.state[3]
            if abs(v) > d.ff_deadband:
                return math.copysign(d.coulomb_v, v)
        return 0.0

    def finish(self) -> None:
        """Time update of the estimator with the input that was applied; none while swinging outside the
        catch region (the filter is seeded there: predicting the upright model through a swing of seconds
        grows its covariance to a rank-one matrix whose next update cannot be inverted)."""
        if self.mode == _SWING_UP and self.in_catch_since is None:
            return
        self.estimator.predict(self.u)

    def catch_up(self, t: float, dt: float, max_steps: int = 50) -> int:
        """Predict through the periods a late cycle missed (the driver held the last command through them).

        The filter steps one period per cycle; when the loop skipped deadlines, ``t`` is several periods
        after the last cycle and the prediction must cover them, or every sample looks far off and is
        gated away. Returns the extra steps taken (at most ``max_steps``; longer gaps are stale data).
        """
        last, self._last_t = self._last_t, t
        if last is None or not self.estimator.initialised or (self.mode == _SWING_UP and self.in_catch_since is None):
            return 0  # (swinging: no filter there, see finish)
        steps = min(max_steps, round((t - last) / dt) - 1)
        if steps <= 0:  # the usual cycle, one period after the last
            return 0
        for _ in range(steps):
            self.estimator.predict(self.u)
        # after missed periods the prediction is the least sure it gets (and a simulated rig may have
        # paused through the same stall): the next sample is not innovation-gated, only plausibility-checked
        self._resync = True
        return steps

    def update(self, t: float, dt: float, r: Reading, read_time: float = 0.0,
               timer: Callable[[], float] | None = None, started: float | None = None) -> Command:
        """The whole cycle at time ``t`` [s] with period ``dt`` [s] on what the hardware interface read.

        Predict through periods a late cycle missed, estimate (the sample's age is taken at ``t +
        read_time``, the moment the read ended), supervise, control, and predict with the command. With
        ``timer`` (a CPU clock [s]; ``started``: its reading when the update began, if the caller has it)
        the two stages' durations are kept in ``stage_times`` (estimate and supervise; control and
        predict) and the end in ``stage_end``; without one they are 0. This is the one cycle, one path:
        production and tests both run it.
        """
        if timer is None:
            timer = _no_timer
        c0 = timer() if started is None else started
        self.catch_up(t, dt)
        self.estimate(r, t + read_time)
        self.supervise(t, r)
        c1 = timer()
        cmd = self.control()
        self.finish()
        c2 = self.stage_end = timer()
        self.stage_times = (c1 - c0, c2 - c1)
        return cmd
