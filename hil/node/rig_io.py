"""The controller's hardware interface: ``read(t)`` frames into a plain :class:`Reading`, ``write(t, ...)``
a command into a frame. The controller never sees a byte; this module never sees a gain.

Every received frame is counted under one key of ``rx``: ``EncoderSample``, ``DriverStatus``,
``Heartbeat*``, ``foreign_command`` (a MotorCommand on our ID that we did not send), ``stale_sample``
(a repeated or late sample counter: duplicated, reordered), ``counter_jump`` (a counter too far ahead:
corrupted, or a restarted node), or the codec's drop reasons (``unknown_id``, ``bad_length``,
``bad_crc``, ``bad_value``, ``error_frame``, ``remote``, ``extended``).
"""

from __future__ import annotations

import functools
import math
from collections import Counter
from collections.abc import Callable
from dataclasses import replace
from typing import Any

from hil.control.angles import wrap_angle
from hil.control.interfaces import Reading
from hil.params import Encoders
from hil.protocol import (
    DROP_REASONS,
    Codec,
    DriverStatus,
    EncoderSample,
    Heartbeat,
    MotorCommand,
    RollingCounter,
    next_counter,
)
from hil.transport import FrameIO, describe_error_frame, recv_all

_new = object.__new__

# The ``rx`` keys of frames the controller dropped: the codec's reasons and the counter and command checks.
DROPPED = (*DROP_REASONS, "stale_sample", "counter_jump", "foreign_command")


def calibrate(enc: Encoders, sample: EncoderSample) -> tuple[float, float]:
    """(theta [rad] wrapped to [-pi, pi), x [m]) from raw counts, by the rig's calibration.

    A count n means the shaft is somewhere in [n, n + 1) counts: the centre, n + 1/2, is the unbiased
    reading (taking n itself biases every reading by half a count, which an LQR turns into a standing
    cart offset of K_theta / K_x times that bias).
    """
    x = enc.cart_sign * (sample.cart_count + 0.5) * enc.cart_m_per_count + enc.cart_offset_m
    theta = enc.pend_sign * (sample.pend_count + 0.5) * enc.pend_rad_per_count + enc.pend_offset_rad
    return wrap_angle(theta), x


def hanging_offset(enc: Encoders, pend_count: float) -> float:
    """The ``pend_offset_rad`` [rad] that makes a pendulum hanging at ``pend_count`` (a mean) read pi."""
    theta, _ = calibrate(replace(enc, pend_offset_rad=0.0), EncoderSample(0, pend_count, 0))  # type: ignore[arg-type]
    return math.remainder(math.pi - theta, 2 * math.pi)


def centring_offset(enc: Encoders, cart_count: float) -> float:
    """The ``cart_offset_m`` [m] that makes a cart at ``cart_count`` (a mean) read 0."""
    _, x = calibrate(replace(enc, cart_offset_m=0.0), EncoderSample(cart_count, 0, 0))  # type: ignore[arg-type]
    return -x


class RigInterface:
    """The bus side of the controller: decode, check counters, calibrate; encode and send commands."""

    def __init__(self, io: FrameIO, codec: Codec, enc: Encoders, *, max_sample_gap: int = 10,
                 observer: Callable[[str, Any, float], None] | None = None) -> None:
        self.io, self.codec, self.enc = io, codec, enc
        # sees every frame read, decoded or not: (message name or drop reason, record or None, stamp [s])
        self.observer = observer
        self._names = {v: k for k, v in codec.ids.items()}
        self.sample_counter = RollingCounter(bits=8, max_gap=max_sample_gap, follow_jumps=True)
        self.command_counter = 0
        self.rx: Counter[str] = Counter()
        self.tx: Counter[str] = Counter()
        self.last_sample: EncoderSample | None = None
        self.last_sample_time: float | None = None
        self.status: DriverStatus | None = None
        self.status_time: float | None = None
        self.heartbeats: dict[str, float] = {}
        self._io_faults = 0
        self.tx_failures_in_row = 0
        # the hot path's codec entries, looked up once: the command's fields straight to bytes, the sample's
        # decoder (both raise ProtocolError, a ValueError, as encode and decode do)
        self._command_id, self._encode_command = codec.values_encoder(MotorCommand)
        self._command_bits = codec.signal_bits("MotorCommand", "Counter")
        # every frame received by now in one call (FrameIO.drain; recv until None for an io without it)
        self._drain = getattr(io, "drain", None) or functools.partial(recv_all, io.recv)

    def read(self, now: float) -> Reading:
        """Drain the bus at ``now``; the newest accepted encoder sample and the latest status.

        A new :class:`Reading` each call, built once at the end: the controller may keep the last one.
        """
        sample = sample_time = None
        samples_new = foreign = bus_errors = 0
        bus_off = False
        bus_error_text = ""
        frames = self._drain()
        if frames:
            rx, observer, classify = self.rx, self.observer, self.codec.classify
            for frame in frames:
                rec, reason = classify(frame)
                if observer is not None:
                    observer(reason if rec is None else self._names[frame.arbitration_id], rec, frame.timestamp)
                if rec is None:
                    rx[reason] += 1
                    if reason == "error_frame":
                        bus_errors += 1
                        bus_error_text, off = describe_error_frame(frame)
                        bus_off = bus_off or off
                    continue
                kind = type(rec)
                if kind is EncoderSample:
                    verdict = self.sample_counter.check(rec.counter)
                    if verdict != "ok":
                        # a repeat or a late frame (duplicated, reordered, stale) or a jump (a corrupted
                        # counter, a restarted node): drop it; the counter follows a jump, so one bad
                        # counter costs one sample
                        rx["counter_jump" if verdict == "jump" else "stale_sample"] += 1
                        continue
                    rx["EncoderSample"] += 1
                    sample = rec
                    sample_time = frame.timestamp
                    samples_new += 1
                elif kind is DriverStatus:
                    rx["DriverStatus"] += 1
                    self.status, self.status_time = rec, frame.timestamp
                elif kind is Heartbeat:
                    rx[f"Heartbeat_{rec.node}"] += 1
                    self.heartbeats[rec.node] = frame.timestamp
                elif kind is MotorCommand:
                    rx["foreign_command"] += 1
                    foreign += 1
        io = self.io
        faults = io.stats.get("rx_fault", 0)
        if faults > self._io_faults:
            bus_errors += faults - self._io_faults
            bus_error_text = io.last_error or "receive failed"
            self._io_faults = faults
        tx_failures = self.tx_failures_in_row
        theta = x = 0.0
        if sample is not None:
            theta, x = calibrate(self.enc, sample)
            self.last_sample, self.last_sample_time = sample, sample_time
        # every field set on a bare Reading: a call with 16 keywords costs four times this (test_nodes checks
        # that no field is left out)
        r = _new(Reading)
        r.sample, r.theta, r.x, r.sample_time = sample, theta, x, sample_time
        r.last_sample_time, r.samples_new, r.samples_lost = self.last_sample_time, samples_new, self.sample_counter.lost
        r.status, r.status_time, r.heartbeats = self.status, self.status_time, self.heartbeats
        r.foreign_commands, r.bus_errors, r.bus_off, r.bus_error_text = foreign, bus_errors, bus_off, bus_error_text
        r.tx_failures_in_row = tx_failures
        r.tx_error_text = (io.last_tx_error or "send failed") if tx_failures else ""
        return r

    def write(self, now: float, voltage: float, enable: bool, sample_ref: int = 0) -> bool:
        """Send one MotorCommand; a value the codec refuses becomes 0 V / disable. False if not sent."""
        counter = self.command_counter
        try:
            data = self._encode_command(round(voltage, 3), enable, counter, sample_ref)
        except ValueError:
            self.tx["refused_value"] += 1
            data = self._encode_command(0.0, False, counter, sample_ref)
        self.command_counter = next_counter(counter, self._command_bits)  # the counter's width from the DBC
        ok = self.io.send(self._command_id, data)
        self.tx_failures_in_row = 0 if ok else self.tx_failures_in_row + 1
        self.tx["MotorCommand" if ok else "MotorCommand_failed"] += 1
        return ok

    def send_heartbeat(self, rec: Heartbeat) -> None:
        """Send the controller's heartbeat."""
        arb, data = self.codec.encode(rec)
        self.tx["HeartbeatHil" if self.io.send(arb, data) else "HeartbeatHil_failed"] += 1
