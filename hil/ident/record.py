"""What an identification works from: the encoder samples and motor commands, as decoded CAN frames.

Online and offline runs take the same path: the frames (``can.Message``, stamped on the run's clock) go
through the codec into a :class:`Record`; :func:`read_traces` reads them back from any file python-can's
``LogReader`` reads (``.log``, ``.asc``, ``.blf``, ``.trc``, ...). Stamps are rounded to the microsecond,
what a candump ``.log`` keeps, so a recorded trace gives the same record as the live run.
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
    (t [s], applied voltage [V], current [A]), each sorted by time."""

    t_sample: np.ndarray
    cart_count: np.ndarray
    pend_count: np.ndarray
    t_cmd: np.ndarray
    voltage: np.ndarray
    enable: np.ndarray
    t_status: np.ndarray
    current: np.ndarray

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
    samples: list[tuple[float, int, int]] = []
    cmds: list[tuple[float, float, bool]] = []
    status: list[tuple[float, float]] = []
    for msg in messages:
        rec, _ = codec.classify(msg)
        t = round(float(msg.timestamp), 6)
        if isinstance(rec, EncoderSample):
            samples.append((t, rec.cart_count, rec.pend_count))
        elif isinstance(rec, MotorCommand):
            cmds.append((t, rec.voltage, rec.enable))
        elif isinstance(rec, DriverStatus):
            status.append((t, rec.current))
    samples.sort(key=lambda s: s[0])
    cmds.sort(key=lambda c: c[0])
    s = np.array(samples, dtype=float).reshape(-1, 3)
    c = np.array(cmds, dtype=float).reshape(-1, 3)
    st = np.array(status, dtype=float).reshape(-1, 2)
    return Record(t_sample=s[:, 0], cart_count=s[:, 1].astype(np.int64), pend_count=s[:, 2].astype(np.int64),
                  t_cmd=c[:, 0], voltage=c[:, 1], enable=c[:, 2].astype(bool), t_status=st[:, 0],
                  current=st[:, 1])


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
