"""The CAN side of the rig's firmware nodes: which frames each sends and takes, and when.

Each node works on a :class:`hil.transport.frame_io.FrameIO` and the shared :class:`hil.protocol.Codec`; times are
seconds on the rig's clock, passed in. Every received frame is counted under exactly one key of
``stats``: ``ok``, ``ignored`` (a valid frame of another node), ``unknown_id``, ``bad_length``,
``bad_crc``, ``bad_value``, ``bad_counter_repeat``, ``bad_counter_late``, ``bad_counter_jump``, ``error_frame``,
``remote``,
``extended``.
"""

from __future__ import annotations

import math
from collections import Counter

import can

from firmware_sim.driver import MotorDriver
from firmware_sim.encoder import to_counts
from hil.params import Encoders
from hil.protocol import Codec, DriverStatus, EncoderSample, Heartbeat, MotorCommand, NodeState, next_counter
from hil.transport import FrameIO


class _Sender:
    """What both nodes do to send: encode a record and count it under ``kind`` (or ``kind_failed``)."""

    io: FrameIO
    codec: Codec
    sent: Counter[str]

    def send(self, rec: object, kind: str) -> None:
        arb, data = self.codec.encode(rec)
        self.sent[kind if self.io.send(arb, data) else f"{kind}_failed"] += 1


class Periodic:
    """A schedule of absolute due times with a fixed period [s]; ``due(now)`` says whether to send.

    The n-th due time is ``start + n * period``, computed, not summed: a grid of 10 ms stays on exact
    multiples (a window from 2.0 s to 2.5 s holds 50 of them, not 51 by an accumulated rounding error).
    """

    def __init__(self, period: float, start: float = 0.0) -> None:
        self.period = period
        self.restart(start)

    def restart(self, start: float) -> None:
        """Make ``start`` [s] the next due time and the origin of the grid."""
        self._start = start
        self._n = 0
        self.next = start

    def due(self, now: float) -> bool:
        """True once per period; skips missed periods rather than bursting."""
        if now + 1e-12 < self.next:
            return False
        self._n += 1
        self.next = self._start + self._n * self.period
        if self.next <= now:
            self.restart(now + self.period)
        return True


class EncoderNode(_Sender):
    """Sends an EncoderSample every ``1/enc.rate`` s and a heartbeat every 100 ms."""

    def __init__(self, io: FrameIO, codec: Codec, enc: Encoders) -> None:
        self.io, self.codec, self.enc = io, codec, enc
        self.sample_due = Periodic(1.0 / enc.rate)
        self.heartbeat_due = Periodic(codec.period("HeartbeatEncoder"))
        self.counter = 0
        self.hb_counter = 0
        self.sent: Counter[str] = Counter()
        self.last_sample: EncoderSample | None = None
        self.sample_times = [math.nan] * 256  # when the sample of each counter value was taken [s]
        self._sample_id, self._encode_sample = codec.encoder(EncoderSample)

    def make_sample(self, x: float, theta: float) -> EncoderSample:
        """The next sample for true position x [m] and angle theta [rad] (pure; advances the counter)."""
        cart, pend = to_counts(self.enc, x, theta)
        sample = EncoderSample(cart_count=cart, pend_count=pend, counter=self.counter)
        self.counter = next_counter(self.counter, 8)
        return sample

    def tick(self, now: float, x: float, theta: float) -> bool:
        """Send what is due at ``now``; True when a sample went out."""
        sent_sample = False
        if self.sample_due.due(now):
            sample = self.last_sample = self.make_sample(x, theta)
            self.sample_times[sample.counter] = now
            # _Sender.send with the encoder looked up once: a sample goes out every period
            self.sent["EncoderSample" if self.io.send(self._sample_id, self._encode_sample(sample))
                      else "EncoderSample_failed"] += 1
            sent_sample = True
        if now + 1e-12 >= self.heartbeat_due.next and self.heartbeat_due.due(now):  # 10 Hz: test before the call
            self.send(Heartbeat("encoder", NodeState.ACTIVE, self.hb_counter), "HeartbeatEncoder")
            self.hb_counter = next_counter(self.hb_counter, 8)
        return sent_sample


class DriverNode(_Sender):
    """Takes MotorCommand frames into :class:`MotorDriver`; sends DriverStatus (10 ms) and a heartbeat."""

    def __init__(self, io: FrameIO, codec: Codec, driver: MotorDriver) -> None:
        self.io, self.codec, self.driver = io, codec, driver
        self.command_id = codec.frame_id("MotorCommand")
        self.status_due = Periodic(codec.period("DriverStatus"))
        self.current_range = codec.signal_limits("DriverStatus", "Current")  # what the status frame can carry [A]
        self.heartbeat_due = Periodic(codec.period("HeartbeatDriver"))
        self.status_counter = 0
        self.hb_counter = 0
        self.stats: Counter[str] = Counter()
        self.sent: Counter[str] = Counter()
        self.last_command_time: float | None = None
        self.last_command: MotorCommand | None = None  # the last command accepted

    def on_frame(self, frame: can.Message, now: float) -> str:
        """Handle one received frame at ``now``; returns the key it was counted under."""
        rec, reason = self.codec.classify(frame)
        if rec is None:
            if frame.arbitration_id == self.command_id and reason in ("bad_length", "bad_crc", "bad_value"):
                self.driver.on_rejected_frame()
            self.stats[reason] += 1
            return reason
        if not isinstance(rec, MotorCommand):
            self.stats["ignored"] += 1
            return "ignored"
        verdict = self.driver.on_command(rec, now)
        if verdict == "ok":
            self.last_command_time = now
            self.last_command = rec
        self.stats[verdict] += 1
        return verdict

    def status(self, current: float, at_stop: int, current_limited: bool = False) -> DriverStatus:
        """The status record for the driver's present state (pure); the plant gives current and its limit flag."""
        d = self.driver
        lo, hi = self.current_range
        return DriverStatus(
            applied_voltage=round(d.output(at_stop), 3), current=max(lo, min(hi, current)),
            enabled=d.enabled, watchdog_tripped=d.watchdog_tripped, fault_latched=d.fault_latched,
            end_stop_neg=at_stop < 0, end_stop_pos=at_stop > 0, clamped=d.clamped,
            counter=self.status_counter, rejected_count=d.rejected % 256, current_limited=current_limited,
        )

    def tick(self, now: float, current: float, at_stop: int, current_limited: bool = False) -> None:
        """Run the watchdog and send what is due at ``now``."""
        self.driver.tick(now)
        # 100 Hz and 10 Hz against a 1 kHz tick: the due times are compared before the calls
        if now + 1e-12 >= self.status_due.next and self.status_due.due(now):
            self.send(self.status(current, at_stop, current_limited), "DriverStatus")
            self.status_counter = next_counter(self.status_counter, 4)
        if now + 1e-12 >= self.heartbeat_due.next and self.heartbeat_due.due(now):
            d = self.driver
            state = NodeState.FAULT if d.fault_latched else NodeState.ACTIVE if d.enabled else NodeState.IDLE
            self.send(Heartbeat("driver", state, self.hb_counter), "HeartbeatDriver")
            self.hb_counter = next_counter(self.hb_counter, 8)
