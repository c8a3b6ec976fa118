"""``hil check``: bring-up of a rig before the motor is ever enabled.

1. Listen (sending nothing) for ``duration`` seconds: every protocol frame's count, rate against the DBC's
   period, age of the last one, counter gaps, frames that failed to decode; the encoder counts' range
   (move the cart and the pendulum by hand: they must change) and the calibrated position; the driver's
   status; each node's heartbeat state.
2. Calibration hints: with the pendulum hanging at rest, the ``pend_offset_rad`` that makes it read pi
   (so upright reads 0), and the ``cart_offset_m`` that makes the present cart position read 0.
   A pendulum at rest reading near pi is taken to hang: an angle offset that would make the controller park
   the cart off centre (it holds K_theta theta_error + K_x x = 0) is flagged, as is a cart reading beyond
   the end stops.
3. ``--motor-test``, a supervised experiment: ``--volts`` within the driver's limit and ``--pulse`` within
   :func:`pulse_cap` (the cart cannot travel further than the soft limit ``limits.x_max``), both checked
   before the bus opens; re-arm the driver with ``Enable=0``, apply the pulse, stopped early (0 V,
   disable) at the soft limit or at an end-stop flag in DriverStatus; then 0 V / disable. The cart must
   move towards +x for a positive voltage, and the hanging pendulum's first swing must have the sign the
   model gives (:func:`hanging_swing_sign`). What happened, and what to change, is in the report.

A stop signal (``should_stop``) at any point ends it with 0 V / disable on the bus, and a partial report.
"""

from __future__ import annotations

import math
import time
from collections import defaultdict
from collections.abc import Callable
from dataclasses import dataclass
from typing import Any

import numpy as np

from hil.control.design import make_design
from hil.control.model import mass_matrix
from hil.errors import HilError
from hil.node.rig_io import RigInterface, calibrate, centring_offset, hanging_offset
from hil.params import CartPole, RigParams
from hil.protocol import Codec, DriverStatus, EncoderSample, Heartbeat, RollingCounter, all_ids, default_codec
from hil.timing import RealClock
from hil.transport import BusOptions, open_frame_io

RATE_TOLERANCE = 0.2  # a message's measured rate may differ from the DBC's by this share
MIN_MOTION_M = 1e-3  # the motor test must move the cart at least this far [m]
SWING_MIN_RAD = 0.01  # the pendulum's first swing counts from this deflection [rad] (~6 counts of 4096)
HANGING_WITHIN_RAD = 0.3  # a pendulum at rest reading within this of pi [rad] is taken to hang
PARK_TOLERANCE_M = 0.01  # a calibration that parks the cart further off centre than this is flagged [m]
COAST_S = 0.3  # after the pulse, 0 V and disabled, the cart is watched this long [s]
POLL_S = 0.001  # how often the listener drains the bus [s]


@dataclass(frozen=True)
class CheckOptions:
    """What ``hil check`` does: the bus, how long to listen [s], and the motor test (voltage [V], pulse [s])."""

    bus: BusOptions
    duration: float = 3.0
    motor_test: bool = False
    volts: float = 1.5
    pulse: float = 0.2


class _Listener:
    """Per-message statistics of what arrives, fed by the hardware interface's observer."""

    def __init__(self, p: RigParams, codec: Codec) -> None:
        self.p = p
        self.codec = codec
        self.times: dict[str, list[float]] = defaultdict(list)
        self.errors: dict[str, int] = defaultdict(int)
        self.counters = {"EncoderSample": RollingCounter(8, 127)}
        self.cart: list[int] = []
        self.pend: list[int] = []
        self.status: DriverStatus | None = None
        self.heartbeats: dict[str, str] = {}

    def take(self, kind: str, rec: Any, stamp: float) -> None:
        """One frame the hardware interface read: its message name (or drop reason), record, stamp [s]."""
        if rec is None:
            self.errors[kind] += 1
            return
        self.times[kind].append(stamp)
        if isinstance(rec, EncoderSample):
            self.counters["EncoderSample"].check(rec.counter)
            self.cart.append(rec.cart_count)
            self.pend.append(rec.pend_count)
        elif isinstance(rec, DriverStatus):
            self.status = rec
        elif isinstance(rec, Heartbeat):
            self.heartbeats[rec.node] = rec.state.name.lower()

    def report(self, now: float, duration: float) -> dict[str, Any]:
        out: dict[str, Any] = {"messages": {}, "decode_errors": dict(self.errors), "problems": []}
        for name in ("EncoderSample", "DriverStatus", "HeartbeatEncoder", "HeartbeatDriver"):
            ts = self.times.get(name, [])
            period = self.codec.period(name)
            rate = len(ts) / duration
            expected = 1.0 / period if period else None
            if name == "EncoderSample":
                expected = self.p.encoders.rate
            entry = {"count": len(ts), "rate_hz": rate, "expected_hz": expected,
                     "age_of_last_ms": (now - ts[-1]) * 1e3 if ts else None}
            if not ts:
                out["problems"].append(f"no {name} frames")
            elif expected and abs(rate - expected) > RATE_TOLERANCE * expected:
                out["problems"].append(f"{name} at {rate:.1f} Hz, expected {expected:.1f} Hz")
            out["messages"][name] = entry
        out["messages"]["EncoderSample"]["lost_by_counter"] = self.counters["EncoderSample"].lost
        enc = self.p.encoders
        if self.cart:
            cart, pend = np.asarray(self.cart), np.asarray(self.pend)
            theta, x = calibrate(enc, EncoderSample(int(cart[-1]), int(pend[-1]), 0))
            out["encoders"] = {
                "cart_counts_range": [int(cart.min()), int(cart.max())],
                "pend_counts_range": [int(pend.min()), int(pend.max())],
                "cart_moved": bool(cart.max() != cart.min()), "pendulum_moved": bool(pend.max() != pend.min()),
                "theta_rad": theta, "x_m": x,
                "calibration_hint": {
                    "pend_offset_rad_if_hanging_now": hanging_offset(enc, float(pend.mean())),
                    "cart_offset_m_to_zero_here": centring_offset(enc, float(cart.mean())),
                    "pendulum_at_rest": bool(pend.std() < 2.0),
                },
            }
        if self.status is not None:
            s = self.status
            out["driver"] = {"enabled": s.enabled, "applied_voltage_v": s.applied_voltage, "current_a": s.current,
                             "watchdog_tripped": s.watchdog_tripped, "fault_latched": s.fault_latched,
                             "end_stop_neg": s.end_stop_neg, "end_stop_pos": s.end_stop_pos,
                             "rejected_commands": s.rejected_count}
            if s.fault_latched:
                out["problems"].append("the driver reports a latched fault")
            if s.end_stop_neg or s.end_stop_pos:
                out["problems"].append("the cart is at an end stop")
        out["heartbeats"] = dict(self.heartbeats)
        return out


def hanging_swing_sign(cp: CartPole) -> int:
    """The sign of theta's response to the cart's acceleration with the pendulum hanging (+1: theta grows
    when the cart accelerates towards +x, i.e. the bob swings back, towards -x).

    From the pendulum's equation, (J + m l^2) theta_dd + m l cos(theta) x_dd = m g l sin(theta), whose
    coupling term the model's mass matrix holds at upright (cos 0 = 1): at theta = pi it is m l cos(pi), so
    d theta_dd / d x_dd = -m l cos(pi) / (J + m l^2).
    """
    mm = mass_matrix(cp)
    return int(np.sign(-mm[0, 1] * math.cos(math.pi) / mm[0, 0]))


def pulse_cap(p: RigParams, volts: float) -> float:
    """The longest pulse [s] at ``volts`` [V] that cannot carry the cart further than the soft limit
    (``limits.x_max``) from where it starts at rest.

    A bound: during the pulse the cart accelerates at most at the stall force over the cart's mass,
    a = force_per_volt |V| / M (no back-EMF, no friction, the pendulum's mass left out); after it, at 0 V,
    the back-EMF and viscous friction brake it with time constant tau = (M + m + reflected mass) / (b +
    back-EMF damping), so it travels a T^2 / 2 + a T tau; the cap solves that for x_max.
    """
    cp, drive = p.cartpole, p.drive
    a = drive.force_per_volt * abs(volts) / cp.M
    damping = cp.b + drive.back_emf_damping
    tau = (cp.M + cp.m + drive.reflected_mass) / damping if damping > 0 else 0.0
    return -tau + math.sqrt(tau**2 + 2.0 * p.limits.x_max / a)


def check_motor_test_inputs(p: RigParams, volts: float, pulse: float) -> None:
    """:class:`HilError` naming the cap unless ``volts`` [V] is within the driver's limit and ``pulse`` [s]
    within :func:`pulse_cap` at that voltage."""
    if abs(volts) > p.driver.v_limit:
        raise HilError(f"--volts {volts:g} exceeds the driver's limit driver.v_limit = {p.driver.v_limit:g} V")
    cap = pulse_cap(p, volts)
    if pulse > cap:
        raise HilError(
            f"--pulse {pulse:g} s at {volts:g} V exceeds the cap {cap:.3f} s: the drive "
            f"({p.drive.force_per_volt:.3f} N/V) could push the {p.cartpole.M:g} kg cart further than the soft "
            f"limit limits.x_max = {p.limits.x_max * 1e3:.0f} mm"
        )


def park_offset(design_gain: np.ndarray, theta_error: float) -> float:
    """Where [m] a controller ``u = -K x`` parks the cart when its angle reads ``theta_error`` [rad] too high:
    upright is the only rest, so K_theta theta_error + K_x x = 0."""
    k = np.ravel(design_gain)
    return float(-k[0] * theta_error / k[2])


def _listen(rig: RigInterface, clock: RealClock, until: float, send: Any = None,
            stop: Callable[[], str | None] | None = None) -> str | None:
    """Read the bus through ``rig`` until ``until`` [s]; with ``send(now)``, a command every 10 ms. With
    ``stop``, called after every read: the first reason it gives ends the listening early and is returned."""
    next_cmd = clock.now()
    while (now := clock.now()) < until:
        if send is not None and now >= next_cmd:
            send(now)
            next_cmd += 0.01
        rig.read(now)
        if stop is not None and (why := stop()) is not None:
            return why
        time.sleep(min(POLL_S, max(0.0, until - clock.now())))
    return None


def run_check(p: RigParams, opts: CheckOptions, should_stop: Callable[[], bool] | None = None) -> dict[str, Any]:
    """Listen, report, and (``motor_test``) pulse the motor, supervised; always ends with 0 V / disable.
    ``should_stop()`` true (a stop signal) ends it early: the report so far, ``partial`` true."""
    codec = default_codec()
    clock = RealClock()
    lst = _Listener(p, codec)
    io = open_frame_io(opts.bus, clock.now, accept=all_ids(codec), backend_stamps=True)
    # the controller's own hardware interface: its frame classifier, and its command writer (counter, range)
    rig = RigInterface(io, codec, p.encoders, observer=lst.take)
    stopped = (lambda: "interrupted" if should_stop() else None) if should_stop is not None else None

    def command(volts: float, enable: bool) -> None:
        rig.write(clock.now(), volts, enable)

    try:
        t0 = clock.now()
        interrupted = _listen(rig, clock, t0 + opts.duration, stop=stopped)
        report = lst.report(clock.now(), max(clock.now() - t0, 1e-3))
        if opts.motor_test and not interrupted:
            report["motor_test"] = _motor_test(rig, lst, clock, p, opts, command, stopped)
            mt = report["motor_test"]
            interrupted = mt.get("stopped") == "interrupted"
            if not interrupted and not mt["verdict"].startswith("ok"):
                report["problems"].append(f"motor test: {mt['verdict']}")
            pend = mt.get("pendulum")
            if not interrupted and pend and pend["verdict"] != "ok":
                report["problems"].append(f"pendulum sign: {pend['verdict']}")
    finally:
        for _ in range(3):
            command(0.0, False)
        io.shutdown()
    interrupted = interrupted or (should_stop is not None and should_stop())
    if not interrupted:  # after the motor test, which follows the listening at once (the design takes seconds)
        report["calibration_checks"] = _calibration_checks(p, report)
        report["problems"] += report["calibration_checks"]
    report["partial"] = bool(interrupted)
    report["ok"] = not report["problems"] and not interrupted
    return report


def _calibration_checks(p: RigParams, report: dict[str, Any]) -> list[str]:
    """Calibrations that would park the cart off centre: a cart reading beyond the end stops, and (a pendulum
    that reads near hanging at rest) an angle offset the controller turns into a standing cart offset."""
    out: list[str] = []
    e = report.get("encoders")
    if e is None:
        return out
    stop = p.track.length / 2
    if abs(e["x_m"]) > stop:
        out.append(f"the cart reads {e['x_m'] * 1e3:.1f} mm, beyond the end stops (+-{stop * 1e3:.0f} mm): "
                   "encoders.cart_offset_m is wrong (the hint with the cart at the centre of the track is the value)")
    h = e["calibration_hint"]
    error = math.remainder(e["theta_rad"] - math.pi, 2 * math.pi)
    if h["pendulum_at_rest"] and abs(error) < HANGING_WITHIN_RAD:
        park = park_offset(make_design(p, kind="voltage").K_d, error)
        e["park_offset_m_if_hanging"] = park
        if abs(park) > PARK_TOLERANCE_M:
            out.append(f"the hanging pendulum reads {error * 1e3:+.1f} mrad off pi: the controller would park the cart "
                       f"{park * 1e3:+.0f} mm off centre; set [encoders] pend_offset_rad = "
                       f"{h['pend_offset_rad_if_hanging_now']:.6f}")
    return out


def _x_now(lst: _Listener, enc: Any) -> float:
    return calibrate(enc, EncoderSample(lst.cart[-1], lst.pend[-1], 0))[1]


def _motor_test(rig: RigInterface, lst: _Listener, clock: RealClock, p: RigParams, opts: CheckOptions,
                command: Any, stopped: Callable[[], str | None] | None) -> dict[str, Any]:
    """Re-arm, pulse ``opts.volts`` for ``opts.pulse`` s, stopped early (0 V, disable) at the soft cart limit,
    at an end-stop flag of the driver, or by a stop signal; then the direction of the cart and the pendulum."""
    enc, x_max = p.encoders, p.limits.x_max
    out: dict[str, Any] = {"volts": opts.volts, "pulse_s": opts.pulse, "pulse_cap_s": pulse_cap(p, opts.volts)}
    why = _listen(rig, clock, clock.now() + 0.1, send=lambda now: command(0.0, False), stop=stopped)  # re-arm
    if why:
        return {**out, "stopped": why, "verdict": "interrupted before the pulse"}
    if not lst.cart:
        return {**out, "verdict": "no encoder samples: cannot see the cart"}
    before = _x_now(lst, enc)
    out["x_before_m"] = before
    st = lst.status
    if st is not None and (st.end_stop_neg or st.end_stop_pos):
        return {**out, "verdict": "refused: the driver reports the cart at an end stop; move it towards the centre"}
    if abs(before) >= x_max:
        return {**out, "verdict": f"refused: the cart is at {before * 1e3:.1f} mm, outside the soft limit "
                                  f"+-{x_max * 1e3:.0f} mm (limits.x_max); move it towards the centre"}
    i0 = len(lst.pend)
    theta0 = calibrate(enc, EncoderSample(lst.cart[-1], lst.pend[-1], 0))[0]
    status_seen = len(lst.times.get("DriverStatus", []))

    def watch() -> str | None:
        if stopped is not None and (why := stopped()) is not None:
            return why
        s = lst.status
        fresh = len(lst.times.get("DriverStatus", [])) > status_seen
        if fresh and s is not None and (s.end_stop_neg or s.end_stop_pos):
            out["end_stop_side"] = "+x" if s.end_stop_pos else "-x"
            return "end stop"
        x = _x_now(lst, enc)
        if abs(x) >= x_max or abs(x - before) >= x_max:
            return "soft limit"
        return None

    t_start = clock.now()
    why = _listen(rig, clock, t_start + opts.pulse, send=lambda now: command(opts.volts, True), stop=watch)
    t_stop = clock.now()
    command(0.0, False)  # at once, not at the next 10 ms tick
    at_stop = _x_now(lst, enc)
    coast_end = clock.now() + COAST_S
    if why is None:  # 0 V and disabled: the cart coasts; what it meets still counts
        why = _listen(rig, clock, coast_end, send=lambda now: command(0.0, False), stop=watch)
        at_stop = _x_now(lst, enc) if why is not None else at_stop
    if why != "interrupted":
        why_late = _listen(rig, clock, coast_end, send=lambda now: command(0.0, False), stop=stopped)
        why = why_late or why
    after = _x_now(lst, enc)
    moved = after - before
    out.update({"x_at_stop_m": at_stop, "x_after_m": after, "moved_m": moved, "stopped": why,
                "pulse_run_s": t_stop - t_start})
    out["verdict"] = _verdict(why, moved, at_stop, lst, p, opts, out.get("end_stop_side", "?"))
    if why != "interrupted" and abs(moved) >= MIN_MOTION_M:
        thetas = [calibrate(enc, EncoderSample(0, c, 0))[0] for c in lst.pend[i0:]]
        out["pendulum"] = _pendulum_sign(p, opts.volts, theta0, thetas)
    return out


def _verdict(why: str | None, moved: float, at_stop: float, lst: _Listener, p: RigParams, opts: CheckOptions,
             side: str) -> str:
    """What happened in words: the supervisor's stop (``side``: the end stop's), or the direction of the motion."""
    enc = p.encoders
    if why == "interrupted":
        return f"interrupted by a stop signal: 0 V and disabled at {at_stop * 1e3:.1f} mm"
    if why == "soft limit":
        return (f"stopped at the soft limit at {at_stop * 1e3:.1f} mm (limits.x_max {p.limits.x_max * 1e3:.0f} mm), "
                f"moved {moved * 1e3:.1f} mm")
    if why == "end stop":
        return f"end stop hit ({side}) at {at_stop * 1e3:.1f} mm: stopped, moved {moved * 1e3:.1f} mm"
    if abs(moved) < MIN_MOTION_M:
        return f"the cart moved {moved * 1e3:.2f} mm: no motion (driver not enabled? status: {lst.status})"
    if np.sign(moved) == np.sign(opts.volts):
        return f"ok, moved {moved * 1e3:.1f} mm"
    return ("reversed: +V moved the cart towards -x; swap the motor leads, or set encoders.cart_sign = "
            f"{-enc.cart_sign} if the encoder counts the wrong way")


def _pendulum_sign(p: RigParams, volts: float, theta0: float, thetas: list[float]) -> dict[str, Any]:
    """The hanging pendulum's first swing [rad] against the sign :func:`hanging_swing_sign` expects for a pulse of
    ``volts`` [V] (the cart's +V direction is the reference, as in the cart's check)."""
    expected = hanging_swing_sign(p.cartpole) * int(np.sign(volts))
    out: dict[str, Any] = {"theta_before_rad": theta0, "expected_sign": expected}
    if abs(math.remainder(theta0 - math.pi, 2 * math.pi)) > HANGING_WITHIN_RAD:
        return {**out, "verdict": f"not hanging (reads {theta0:.3f} rad, not near pi): let it hang at rest for the "
                                  "sign check, or fix encoders.pend_offset_rad"}
    swing = [math.remainder(t - theta0, 2 * math.pi) for t in thetas]
    first = next((d for d in swing if abs(d) >= SWING_MIN_RAD), None)
    if first is None:
        peak = max((abs(d) for d in swing), default=0.0)
        return {**out, "first_swing_rad": None,
                "verdict": f"the pendulum did not swing (|dtheta| <= {peak:.4f} rad): is it free, is its encoder read?"}
    out["first_swing_rad"] = first
    if int(np.sign(first)) == expected:
        return {**out, "verdict": "ok"}
    return {**out, "verdict": f"reversed: the pendulum swung the wrong way for the model's sign convention; set "
                              f"encoders.pend_sign = {-p.encoders.pend_sign}"}


def format_report(r: dict[str, Any]) -> str:
    """The report for people."""
    lines = []
    for name, m in r["messages"].items():
        age = "-" if m["age_of_last_ms"] is None else f"{m['age_of_last_ms']:.1f} ms"
        exp = f"{m['expected_hz']:.1f}" if m["expected_hz"] else "?"
        lines.append(f"{name:18s} {m['count']:6d} frames  {m['rate_hz']:8.1f} Hz (expected {exp})  last {age} ago")
    if "encoders" in r:
        e = r["encoders"]
        lines.append(f"encoders: theta {e['theta_rad']:.4f} rad, x {e['x_m'] * 1e3:.2f} mm; cart counts "
                     f"{e['cart_counts_range']} ({'moved' if e['cart_moved'] else 'still'}), pendulum counts "
                     f"{e['pend_counts_range']} ({'moved' if e['pendulum_moved'] else 'still'})")
        h = e["calibration_hint"]
        lines.append(f"calibration: if the pendulum hangs at rest now, set [encoders] pend_offset_rad = "
                     f"{h['pend_offset_rad_if_hanging_now']:.6f}; to make this cart position 0, "
                     f"cart_offset_m = {h['cart_offset_m_to_zero_here']:.6f}")
    if "driver" in r:
        lines.append("driver: " + ", ".join(f"{k} {v}" for k, v in r["driver"].items()))
    if r.get("heartbeats"):
        lines.append("heartbeats: " + ", ".join(f"{k} {v}" for k, v in r["heartbeats"].items()))
    if r["decode_errors"]:
        lines.append("dropped: " + ", ".join(f"{k} {v}" for k, v in r["decode_errors"].items()))
    if "motor_test" in r:
        mt = r["motor_test"]
        lines.append(f"motor test: {mt['verdict']} ({mt['volts']:g} V for {mt['pulse_s']:g} s, cap "
                     f"{mt['pulse_cap_s']:.3f} s)")
        if "pendulum" in mt:
            lines.append(f"pendulum sign: {mt['pendulum']['verdict']}")
    if r.get("partial"):
        lines.append(f"partial: stopped by {r.get('interrupted_by') or 'a stop signal'}; 0 V and disabled on the bus")
    elif r["ok"]:
        lines.append("OK")
    if r["problems"]:
        lines.append("PROBLEMS: " + "; ".join(r["problems"]))
    return "\n".join(lines)
