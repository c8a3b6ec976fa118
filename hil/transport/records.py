"""Frame records (``hil bench``, ``firmware-sim --frame-log``): a :class:`hil.transport.FrameIO` listener that
keeps every frame's times.

Records are ``(t, rx, id, data, t_backend)``: ``t`` on the loop's clock (the FrameIO stamp: the send
call, or the moment the receiver took the frame off the bus), ``rx`` 1 for received, ``t_backend``
the backend's timestamp of a received frame converted to the loop's clock (kernel receive time on
udp_multicast/socketcan, send time on ``virtual``), else NaN. Files are CSV, one record a line.
"""

from __future__ import annotations

import math
from array import array
from typing import Any

import can


class FrameRecorder(can.Listener):
    """Keeps ``(t, rx, id, data, t_backend)`` of every frame a FrameIO sees, in flat arrays (cheap appends)."""

    def __init__(self, backend: Any = None) -> None:
        """``backend``: the FrameIO whose ``last_backend_time`` stamps received frames (None: NaN)."""
        self.t = array("d")
        self.rx = array("b")
        self.ids = array("H")
        self.data: list[bytes] = []
        self.t_backend = array("d")
        self.backend = backend  # a FrameIO keeping backend stamps: its last_backend_time is the frame just received

    def on_message_received(self, msg: can.Message) -> None:
        """Record one frame (FrameIO calls this for every frame sent and received)."""
        self.t.append(msg.timestamp)
        rx = 1 if msg.is_rx else 0
        self.rx.append(rx)
        self.ids.append(msg.arbitration_id)
        self.data.append(bytes(msg.data))
        self.t_backend.append(self.backend.last_backend_time if (rx and self.backend is not None) else math.nan)

    def records(self) -> list[tuple[float, int, int, bytes, float]]:
        """All records in arrival order."""
        return list(zip(self.t, self.rx, self.ids, self.data, self.t_backend))

    def save(self, path: str) -> None:
        """Write the records as CSV (``t,rx,id,data_hex,t_backend``)."""
        with open(path, "w", encoding="ascii") as fh:
            fh.write("t,rx,id,data,t_backend\n")
            for t, rx, i, d, tb in self.records():
                fh.write(f"{t!r},{rx},{i},{d.hex()},{tb!r}\n")


def load_records(path: str) -> list[tuple[float, int, int, bytes, float]]:
    """Read a file written by :meth:`FrameRecorder.save`."""
    out = []
    with open(path, encoding="ascii") as fh:
        next(fh)
        for line in fh:
            t, rx, i, d, tb = line.rstrip("\n").split(",")
            out.append((float(t), int(rx), int(i), bytes.fromhex(d), float(tb)))
    return out
