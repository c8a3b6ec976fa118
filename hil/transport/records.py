"""Frame records for ``hil bench``: a :class:`hil.transport.frame_io.FrameIO` listener that keeps every frame's times,
and a bus adapter that keeps the backend's own receive timestamp.

Records are ``(t, rx, id, data, t_backend)``: ``t`` on the loop's clock (the FrameIO stamp: the send
call, or the moment the receiver took the frame off the bus), ``rx`` 1 for received, ``t_backend``
the backend's timestamp of a received frame converted to the loop's clock (kernel receive time on
udp_multicast/socketcan, send time on ``virtual``), else NaN. Files are CSV, one record a line.
"""

from __future__ import annotations

import math
import time
from array import array
from collections import Counter
from typing import Any

import can


def realtime_offset(samples: int = 9) -> float:
    """``time.time() - time.perf_counter()`` [s] (CLOCK_REALTIME minus CLOCK_MONOTONIC), the median of a few."""
    offs = sorted(time.time() - time.perf_counter() for _ in range(samples))
    return offs[len(offs) // 2]


class FrameRecorder(can.Listener):
    """Keeps ``(t, rx, id, data, t_backend)`` of every frame a FrameIO sees, in flat arrays (cheap appends)."""

    def __init__(self, backend: Any = None) -> None:
        self.t = array("d")
        self.rx = array("b")
        self.ids = array("H")
        self.data: list[bytes] = []
        self.t_backend = array("d")
        self.backend = backend  # a StampingBus: its last_backend_ts belongs to the frame just received

    def on_message_received(self, msg: can.Message) -> None:
        """Record one frame (FrameIO calls this for every frame sent and received)."""
        self.t.append(msg.timestamp)
        rx = 1 if msg.is_rx else 0
        self.rx.append(rx)
        self.ids.append(msg.arbitration_id)
        self.data.append(bytes(msg.data))
        self.t_backend.append(self.backend.last_backend_ts if (rx and self.backend is not None) else math.nan)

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


class StampingBus:
    """A python-can bus seen through FrameIO: keeps the backend timestamp, filters IDs, drops own echoes.

    - ``last_backend_ts``: the backend timestamp of the last frame returned, on the perf_counter clock
      (``offset`` [s] subtracted: :func:`realtime_offset` for backends stamping CLOCK_REALTIME).
    - ``accept``: IDs to pass; the others are dropped here, as kernel filters would (python-can's
      software filters end ``recv(0)`` at the first frame they drop, which leaves frames queued).
    - ``drop_echo``: drop frames equal to ones sent here (udp_multicast loops them back).
    """

    def __init__(self, bus: can.BusABC, *, offset: float = 0.0, accept: set[int] | None = None,
                 drop_echo: bool = False) -> None:
        self.bus = bus
        self.offset = offset
        self.accept = accept
        self.drop_echo = drop_echo
        self._echo: Counter[tuple[int, bytes]] = Counter()
        self.last_backend_ts = math.nan
        self.last_encoder_arrival: float | None = None
        self.encoder_id: int | None = None
        self.dropped: Counter[str] = Counter()

    def send(self, msg: can.Message, timeout: float | None = None) -> None:
        """Send on the wrapped bus (remembering the frame when echoes are dropped)."""
        self.bus.send(msg, timeout=timeout)
        if self.drop_echo:
            self._echo[(msg.arbitration_id, bytes(msg.data))] += 1

    def recv(self, timeout: float | None = None) -> can.Message | None:
        """The next accepted frame within ``timeout`` [s] (0: whatever is queued now), else None."""
        end = None if timeout is None else time.perf_counter() + timeout
        while True:
            left = None if end is None else max(0.0, end - time.perf_counter())
            msg = self.bus.recv(timeout=left)
            if msg is None:
                return None
            if self.drop_echo:
                key = (msg.arbitration_id, bytes(msg.data))
                if self._echo[key] > 0:
                    self._echo[key] -= 1
                    self.dropped["echo"] += 1
                    continue
            if self.accept is not None and msg.arbitration_id not in self.accept:
                self.dropped["filtered"] += 1
                continue
            self.last_backend_ts = msg.timestamp - self.offset
            if msg.arbitration_id == self.encoder_id:
                self.last_encoder_arrival = self.last_backend_ts
            return msg

    @property
    def state(self) -> Any:
        """The wrapped bus's state."""
        return self.bus.state

    def shutdown(self) -> None:
        """Shut the wrapped bus down."""
        self.bus.shutdown()
