"""What an identification works from: the encoder samples and motor commands, as decoded CAN frames.

Online and offline runs take the same path: the frames (``can.Message``, stamped on the run's clock) go
through the codec into a :class:`Record`. Its time base is the encoder node's own sample clock: sample k is
at (its unwrapped 8-bit counter) x the DBC's EncoderSample period, and each command sits after the sample
its SampleRef names by its measured latency (at most one period). A real encoder samples on its own crystal;
the arrival stamps carry the bus's and the host's jitter (and, against a simulated rig on a host too busy to
run it in real time, a rig whose time runs slower than the wall clock). :func:`read_traces` reads them
back from any file python-can's ``LogReader`` reads (``.log``, ``.asc``, ``.blf``, ``.trc``, ...). Stamps
are rounded to the microsecond, what a candump ``.log`` keeps, so a trace gives the same record as the run.
"""

from __future__ import annotations

from collections.abc import Iterable, Sequence
from dataclasses import dataclass
from pathlib import Path

import can
import numpy as np

from hil.errors import HilError
from hil.protocol import Codec, DriverStatus, EncoderSample, MotorCommand, default_codec

MIN_SAMPLES = 2000  # two seconds at 1 kHz: shorter records cannot carry an experiment


class RecordError(HilError):
    """A file or record that cannot be identified from (unreadable, no frames of ours, too short)."""


class Collector(can.Listener):
    """A listener that keeps a copy of every frame it sees (a FrameIO's ``listener``)."""

    def __init__(self) -> None:
        self.messages: list[can.Message] = []

    def on_message_received(self, msg: can.Message) -> None:
        self.messages.append(can.Message(timestamp=msg.timestamp, arbitration_id=msg.arbitration_id,
                                         is_extended_id=msg.is_extended_id, data=bytes(msg.data),
                                         is_rx=msg.is_rx, is_error_frame=msg.is_error_frame))


@dataclass(frozen=True)
class Record:
    """Encoder samples (t [s], counts), motor commands (t [s], voltage [V], enable) and driver status
    (t [s] on the encoder clock, current [A], applied voltage [V], whether the current limit acted),
    each sorted by time."""

    t_sample: np.ndarray
    cart_count: np.ndarray
    pend_count: np.ndarray
    t_cmd: np.ndarray
    voltage: np.ndarray
    enable: np.ndarray
    t_status: np.ndarray
    current: np.ndarray
    status_voltage: np.ndarray | None = None
    status_limited: np.ndarray | None = None

    @property
    def duration(self) -> float:
        """Seconds from the first to the last encoder sample."""
        return float(self.t_sample[-1] - self.t_sample[0]) if self.t_sample.size else 0.0

    def applied(self) -> np.ndarray:
        """The voltage each command puts on the motor [V]: its voltage when enabled, else 0."""
        return np.where(self.enable, self.voltage, 0.0)


def from_messages(messages: Iterable[can.Message], codec: Codec | None = None) -> Record:
    """The record of ``messages``: frames of ours that decode; every other frame is skipped."""
    codec = codec or default_codec()
    samples: list[tuple[float, int, int, int]] = []
    cmds: list[tuple[float, float, bool, int]] = []
    status: list[tuple[float, float, float, bool]] = []
    for msg in messages:
        rec, _ = codec.classify(msg)
        t = round(float(msg.timestamp), 6)
        if isinstance(rec, EncoderSample):
            samples.append((t, rec.cart_count, rec.pend_count, rec.counter))
        elif isinstance(rec, MotorCommand):
            cmds.append((t, rec.voltage, rec.enable, rec.sample_ref))
        elif isinstance(rec, DriverStatus):
            status.append((t, rec.current, rec.applied_voltage, rec.current_limited or rec.clamped))
    samples.sort(key=lambda s: s[0])
    cmds.sort(key=lambda c: c[0])
    period = codec.period("EncoderSample")
    t_s, kept, tau = _sample_clock(samples, period)
    s = np.array([samples[i][:3] for i in kept], dtype=float).reshape(-1, 3)
    counters = [samples[i][3] for i in kept]
    c = np.array([_command_time(cmd, t_s, tau, counters, period) + cmd[1:3] for cmd in cmds],
                 dtype=float).reshape(-1, 3)
    order = np.argsort(c[:, 0], kind="stable")
    c = c[order]
    status.sort(key=lambda r: r[0])
    st = np.array(status, dtype=float).reshape(-1, 4)
    # the status frames carry no SampleRef: their arrival stamps go onto the encoder clock by interpolation
    t_st = np.round(np.interp(st[:, 0], t_s, tau), 6) if t_s.size > 1 else st[:, 0]
    return Record(t_sample=tau, cart_count=s[:, 1].astype(np.int64), pend_count=s[:, 2].astype(np.int64),
                  t_cmd=c[:, 0], voltage=c[:, 1], enable=c[:, 2].astype(bool), t_status=t_st,
                  current=st[:, 1], status_voltage=st[:, 2], status_limited=st[:, 3].astype(bool))


def _sample_clock(samples: list[tuple[float, int, int, int]], period: float) -> tuple[np.ndarray, list[int],
                                                                                        np.ndarray]:
    """(arrival stamps, indices kept, encoder-clock times [s]): repeats and late frames (a counter step of
    0 or over half the range) are dropped; the first sample's arrival is the clock's origin."""
    kept: list[int] = []
    n_total = 0
    steps: list[int] = []
    last = None
    for i, smp in enumerate(samples):
        if last is not None:
            step = (smp[3] - last) % 256
            if step == 0 or step > 128:
                continue
            n_total += step
        kept.append(i)
        steps.append(n_total)
        last = smp[3]
    t_arr = np.array([samples[i][0] for i in kept], dtype=float)
    t0 = t_arr[0] if t_arr.size else 0.0
    return t_arr, kept, np.round(t0 + np.array(steps, dtype=float) * period, 6)


def _command_time(cmd: tuple[float, float, bool, int], t_arr: np.ndarray, tau: np.ndarray, counters: list[int],
                  period: float) -> tuple[float]:
    """A command's time on the encoder clock: after the newest sample with its SampleRef that had arrived
    by its stamp, by the latency between the two stamps (0..one period)."""
    if not t_arr.size:
        return (cmd[0],)
    j = int(np.searchsorted(t_arr, cmd[0], side="right")) - 1
    for k in range(j, max(-1, j - 256), -1):
        if counters[k] == cmd[3]:
            return (round(float(tau[k] + min(max(cmd[0] - t_arr[k], 0.0), period)), 6),)
    if j < 0:  # before the first sample
        return (round(float(tau[0] - (t_arr[0] - cmd[0])), 6),)
    return (round(float(tau[j] + min(max(cmd[0] - t_arr[j], 0.0), period)), 6),)


def check_usable(rec: Record, source: str) -> Record:
    """``rec``, or :class:`RecordError` naming ``source`` when it is too short or has no commands."""
    if rec.t_sample.size < MIN_SAMPLES:
        raise RecordError(f"{source}: {rec.t_sample.size} encoder samples; an identification needs at least "
                          f"{MIN_SAMPLES} (a record of the experiments of hil identify)")
    if rec.t_cmd.size == 0 or not rec.enable.any():
        raise RecordError(f"{source}: no enabled motor command: nothing excited the rig")
    return rec


def read_traces(paths: Sequence[str | Path], codec: Codec | None = None) -> Record:
    """The record of one or more CAN trace files (any format ``can.LogReader`` reads), frames merged."""
    messages: list[can.Message] = []
    for path in paths:
        p = Path(path)
        if not p.is_file():
            raise RecordError(f"{path}: no such file")
        try:
            with can.LogReader(str(p)) as reader:
                messages.extend(reader)
        except Exception as err:  # an unknown suffix, or each reader's own kinds on a malformed file
            raise RecordError(f"{path}: not a readable CAN trace ({type(err).__name__}: {err})") from None
    return check_usable(from_messages(messages, codec), ", ".join(str(p) for p in paths))
