"""The controller's hardware interface: ``read(t)`` frames into a plain :class:`Reading`, ``write(t, ...)``
a command into a frame. The controller never sees a byte; this module never sees a gain.

Every received frame is counted under one key of ``rx``: ``EncoderSample``, ``DriverStatus``,
``Heartbeat*``, ``foreign_command`` (a MotorCommand on our ID that we did not send), ``stale_sample``
(a repeated or late sample counter: duplicated, reordered), ``counter_jump`` (a counter too far ahead:
corrupted, or a restarted node), or the codec's drop reasons (``unknown_id``, ``bad_length``,
``bad_crc``, ``bad_value``, ``error_frame``, ``remote``, ``extended``).
"""

from __future__ import annotations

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
from hil.transport import FrameIO, describe_error_frame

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
        self._command_id, self._encode_command = codec.encoder(MotorCommand)

    def read(self, now: float) -> Reading:
        """Drain the bus at ``now``; the newest accepted encoder sample and the latest status."""
        r = Reading()
        recv, classify, observer = self.io.recv, self.codec.classify, self.observer
        while (frame := recv(0.0)) is not None:
            rec, reason = classify(frame)
            if observer is not None:
                observer(reason if rec is None else self._names[frame.arbitration_id], rec, frame.timestamp)
            if rec is None:
                self.rx[reason] += 1
                if reason == "error_frame":
                    r.bus_errors += 1
                    r.bus_error_text, off = describe_error_frame(frame)
                    r.bus_off = r.bus_off or off
                continue
            if isinstance(rec, EncoderSample):
                verdict = self.sample_counter.check(rec.counter)
                if verdict != "ok":
                    # a repeat or a late frame (duplicated, reordered, stale) or a jump (a corrupted
                    # counter, a restarted node): drop it; the counter follows a jump, so one bad
                    # counter costs one sample
                    self.rx["counter_jump" if verdict == "jump" else "stale_sample"] += 1
                    continue
                self.rx["EncoderSample"] += 1
                r.sample = rec
                r.sample_time = frame.timestamp
                r.samples_new += 1
            elif isinstance(rec, DriverStatus):
                self.rx["DriverStatus"] += 1
                self.status, self.status_time = rec, frame.timestamp
            elif isinstance(rec, Heartbeat):
                self.rx[f"Heartbeat_{rec.node}"] += 1
                self.heartbeats[rec.node] = frame.timestamp
            elif isinstance(rec, MotorCommand):
                self.rx["foreign_command"] += 1
                r.foreign_commands += 1
        faults = self.io.stats["rx_fault"]
        if faults > self._io_faults:
            r.bus_errors += faults - self._io_faults
            r.bus_error_text = self.io.last_error or "receive failed"
        self._io_faults = faults
        r.tx_failures_in_row = self.tx_failures_in_row
        if self.tx_failures_in_row:
            r.tx_error_text = self.io.last_tx_error or "send failed"
        if r.sample is not None:
            r.theta, r.x = calibrate(self.enc, r.sample)
            self.last_sample, self.last_sample_time = r.sample, r.sample_time
        r.samples_lost = self.sample_counter.lost
        r.last_sample_time = self.last_sample_time
        r.status, r.status_time = self.status, self.status_time
        r.heartbeats = self.heartbeats
        return r

    def write(self, now: float, voltage: float, enable: bool, sample_ref: int = 0) -> bool:
        """Send one MotorCommand; a value the codec refuses becomes 0 V / disable. False if not sent."""
        cmd = MotorCommand(round(voltage, 3), enable, self.command_counter, sample_ref)
        try:
            data = self._encode_command(cmd)
        except ValueError:
            self.tx["refused_value"] += 1
            data = self._encode_command(MotorCommand(0.0, False, self.command_counter, sample_ref))
        self.command_counter = next_counter(self.command_counter, 4)
        ok = self.io.send(self._command_id, data)
        self.tx_failures_in_row = 0 if ok else self.tx_failures_in_row + 1
        self.tx["MotorCommand" if ok else "MotorCommand_failed"] += 1
        return ok

    def send_heartbeat(self, rec: Heartbeat) -> None:
        """Send the controller's heartbeat."""
        arb, data = self.codec.encode(rec)
        self.tx["HeartbeatHil" if self.io.send(arb, data) else "HeartbeatHil_failed"] += 1
