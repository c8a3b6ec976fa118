"""``hil check``: bring-up of a rig before the motor is ever enabled.

1. Listen (sending nothing) for ``duration`` seconds: every protocol frame's count, rate against the DBC's
   period, age of the last one, counter gaps, frames that failed to decode; the encoder counts' range
   (move the cart and the pendulum by hand: they must change) and the calibrated position; the driver's
   status; each node's heartbeat state.
2. Calibration hints: with the pendulum hanging at rest, the ``pend_offset_rad`` that makes it read pi
   (so upright reads 0), and the ``cart_offset_m`` that makes the present cart position read 0.
3. ``--motor-test``: re-arm the driver with ``Enable=0``, apply ``--volts`` for ``--pulse`` seconds, then
   0 V / disable; the cart must move towards +x for a positive voltage. A reversed or absent motion is
   reported with what to change.
"""

from __future__ import annotations

import time
from collections import defaultdict
from dataclasses import dataclass
from typing import Any

import numpy as np

from hil.node.rig_io import RigInterface, calibrate, centring_offset, hanging_offset
from hil.params import RigParams
from hil.protocol import Codec, DriverStatus, EncoderSample, Heartbeat, RollingCounter, all_ids, default_codec
from hil.timing import RealClock
from hil.transport import BusOptions, open_frame_io

RATE_TOLERANCE = 0.2  # a message's measured rate may differ from the DBC's by this share
MIN_MOTION_M = 1e-3  # the motor test must move the cart at least this far [m]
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


def _listen(rig: RigInterface, clock: RealClock, until: float, send: Any = None) -> None:
    """Read the bus through ``rig`` until ``until`` [s]; with ``send(now)``, a command every 10 ms."""
    next_cmd = clock.now()
    while (now := clock.now()) < until:
        if send is not None and now >= next_cmd:
            send(now)
            next_cmd += 0.01
        rig.read(now)
        time.sleep(min(POLL_S, max(0.0, until - clock.now())))


def run_check(p: RigParams, opts: CheckOptions) -> dict[str, Any]:
    """Listen, report, and (``motor_test``) pulse the motor; always ends with 0 V / disable."""
    codec = default_codec()
    clock = RealClock()
    lst = _Listener(p, codec)
    io = open_frame_io(opts.bus, clock.now, accept=all_ids(codec), backend_stamps=True)
    # the controller's own hardware interface: its frame classifier, and its command writer (counter, range)
    rig = RigInterface(io, codec, p.encoders, observer=lst.take)

    def command(volts: float, enable: bool) -> None:
        rig.write(clock.now(), volts, enable)

    try:
        t0 = clock.now()
        _listen(rig, clock, t0 + opts.duration)
        report = lst.report(clock.now(), opts.duration)
        if opts.motor_test:
            report["motor_test"] = _motor_test(rig, lst, clock, p, opts, command)
            if report["motor_test"]["verdict"] != "ok":
                report["problems"].append(f"motor test: {report['motor_test']['verdict']}")
    finally:
        for _ in range(3):
            command(0.0, False)
        io.shutdown()
    report["ok"] = not report["problems"]
    return report


def _motor_test(rig: RigInterface, lst: _Listener, clock: RealClock, p: RigParams, opts: CheckOptions,
                command: Any) -> dict[str, Any]:
    if abs(opts.volts) > p.driver.v_limit:
        return {"verdict": f"--volts {opts.volts} exceeds the driver limit {p.driver.v_limit} V"}
    enc = p.encoders
    _listen(rig, clock, clock.now() + 0.1, send=lambda now: command(0.0, False))  # re-arm
    if not lst.cart:
        return {"verdict": "no encoder samples: cannot see the cart"}
    before = calibrate(enc, EncoderSample(lst.cart[-1], lst.pend[-1], 0))[1]
    _listen(rig, clock, clock.now() + opts.pulse, send=lambda now: command(opts.volts, True))
    _listen(rig, clock, clock.now() + 0.3, send=lambda now: command(0.0, False))  # stop, let it coast
    after = calibrate(enc, EncoderSample(lst.cart[-1], lst.pend[-1], 0))[1]
    moved = after - before
    if abs(moved) < MIN_MOTION_M:
        verdict = (f"the cart moved {moved * 1e3:.2f} mm: no motion (driver not enabled? "
                   f"status: {lst.status})")
    elif moved > 0:
        verdict = "ok"
    else:
        verdict = ("reversed: +V moved the cart towards -x; swap the motor leads, or set encoders.cart_sign = "
                   f"{-enc.cart_sign} if the encoder counts the wrong way")
    return {"volts": opts.volts, "pulse_s": opts.pulse, "x_before_m": before, "x_after_m": after,
            "moved_m": moved, "verdict": verdict}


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
        lines.append(f"motor test: {r['motor_test']['verdict']}"
                     + (f" (moved {r['motor_test']['moved_m'] * 1e3:.1f} mm)" if "moved_m" in r["motor_test"] else ""))
    lines.append("OK" if r["ok"] else "PROBLEMS: " + "; ".join(r["problems"]))
    return "\n".join(lines)
