"""FrameIO: the one wrapper around a python-can bus that nodes and the controller see.

``send(id, data) -> bool`` and ``recv(timeout) -> can.Message | None``. It never raises in the real-time
path: errors are counted and reported as status values. It filters IDs in software (the kernel filters
too where the backend has them), drops echoes of its own frames (udp_multicast hands a sender its own
frames back), stamps received frames on the caller's clock, and can keep the backend's own receive stamp
beside that (``hil bench``).
"""

from __future__ import annotations

import math
import time
from collections import Counter, deque
from collections.abc import Callable, Iterable

import can

from hil.transport.inproc import InProcessBus

# linux/can/error.h: error classes in the error frame's ID, controller status in data[1]
_ERR_CLASSES = ((0x001, "TX timeout"), (0x002, "lost arbitration"), (0x004, "controller problem"),
                (0x008, "protocol violation"), (0x010, "transceiver"), (0x020, "no ACK"),
                (0x040, "bus-off"), (0x080, "bus error"), (0x100, "controller restarted"))
_ERR_CTRL = ((0x01, "RX overflow"), (0x02, "TX overflow"), (0x04, "RX warning"), (0x08, "TX warning"),
             (0x10, "RX error-passive"), (0x20, "TX error-passive"), (0x40, "back to error-active"))


def describe_error_frame(msg: can.Message) -> tuple[str, bool]:
    """(what a SocketCAN error frame reports, whether it means bus-off)."""
    what = [name for bit, name in _ERR_CLASSES if msg.arbitration_id & bit]
    if msg.arbitration_id & 0x004 and len(msg.data) > 1:
        what += [name for bit, name in _ERR_CTRL if msg.data[1] & bit]
    return ", ".join(what) or "error frame", bool(msg.arbitration_id & 0x040)


def id_filters(ids: Iterable[int]) -> list[dict[str, int]]:
    """Exact-match python-can filters (kernel filters on socketcan) for 11-bit ``ids``."""
    return [{"can_id": i, "can_mask": 0x7FF, "extended": False} for i in sorted(set(ids))]


def copy_message(msg: can.Message) -> can.Message:
    """An independent copy of ``msg`` (a new Message, a new bytearray), by a plain constructor call."""
    return can.Message(
        timestamp=msg.timestamp, arbitration_id=msg.arbitration_id, is_extended_id=msg.is_extended_id,
        is_remote_frame=msg.is_remote_frame, is_error_frame=msg.is_error_frame, channel=msg.channel,
        dlc=msg.dlc, data=bytearray(msg.data), is_fd=msg.is_fd, is_rx=msg.is_rx, bitrate_switch=msg.bitrate_switch,
        error_state_indicator=msg.error_state_indicator,
    )


class _WireMessage(can.Message):
    """A ``can.Message`` whose deep copy is a plain constructor call.

    python-can's ``virtual`` bus deep-copies every frame per receiver; the generic ``deepcopy`` of a
    Message costs most of a send. The copy made here is just as independent (a new Message, a new
    bytearray) and four times cheaper. Real backends never copy, so nothing changes for them.
    """

    __slots__ = ()

    def __deepcopy__(self, memo: dict) -> can.Message:
        return copy_message(self)

    @classmethod
    def data_frame(cls, arbitration_id: int, data: bytes) -> _WireMessage:
        """``cls(arbitration_id=..., data=..., is_extended_id=False)``: the same attributes, set directly
        (python-can's constructor takes keywords and checks types; this runs for every frame sent)."""
        msg = _new_message(cls)
        msg.timestamp = 0.0
        msg.arbitration_id = arbitration_id
        msg.is_extended_id = msg.is_remote_frame = msg.is_error_frame = msg.is_fd = False
        msg.bitrate_switch = msg.error_state_indicator = False
        msg.is_rx = True
        msg.channel = None
        msg.data = bytearray(data)
        msg.dlc = len(msg.data)
        return msg


_new_message = object.__new__
_data_frame = _WireMessage.data_frame


def recv_all(recv: Callable[[float], can.Message | None]) -> list[can.Message]:
    """``recv(0.0)`` until it returns None: every frame received by now, oldest first (a drain for a receiver
    without one)."""
    out = []
    while (msg := recv(0.0)) is not None:
        out.append(msg)
    return out


class FrameIO:
    """Frames in and out of one python-can bus, with counters; never raises from send/recv.

    ``stats`` counts ``tx``, ``tx_error``, ``rx``, ``rx_error_frames``, ``rx_filtered``, ``rx_own_echo``
    and ``rx_fault`` (the backend failed during receive); ``last_error`` keeps the last backend error
    text, ``last_tx_error`` the last of a send.

    Received frames are stamped on the loop's clock: with ``bus_time_offset`` (wall time minus loop-clock
    time, for a real clock) the backend's own receive stamp is moved onto the loop clock, so a frame's age
    is real (socketcan stamps in the kernel at arrival); otherwise, with ``time_source`` (a simulated
    clock, or a process that wants the moment it took the frame), the frame is stamped with that clock's
    time when it is read. With ``backend_offset`` the backend's stamp, moved onto the loop clock by that
    offset, is also kept as ``last_backend_time`` for each frame returned, and as ``last_arrival`` for
    frames on ``arrival_id`` (the bench measures both and phase-locks to the latter).
    """

    def __init__(self, bus: can.BusABC, *, time_source: Callable[[], float] | None = None,
                 listener: can.Listener | None = None, bus_time_offset: float | None = None,
                 accept_ids: Iterable[int] | None = None, backend_offset: float | None = None,
                 arrival_id: int | None = None) -> None:
        self.bus = bus
        self.accept_ids = None if accept_ids is None else frozenset(accept_ids)
        self._sent_recently: deque[tuple[int, bytes]] = deque(maxlen=16)
        self._sent_ids: set[int] = set()  # only frames on these IDs can be our own echoes
        # hil-inproc hands a bus its own frames only with receive_own_messages: no echo to watch for
        self._echoes = not isinstance(bus, InProcessBus) or bus.receive_own_messages
        self.stats: Counter[str] = Counter()
        self.last_error: str | None = None
        self.last_tx_error: str | None = None
        self._time_source = time_source
        self._bus_time_offset = bus_time_offset
        self._backend_offset = backend_offset
        self.arrival_id = arrival_id
        self.last_backend_time = math.nan
        self.last_arrival: float | None = None
        self.listener = listener  # e.g. a can.Logger: sees every frame sent and received here

    def _transmit(self, msg: can.Message, what: str) -> bool:
        """Hand ``msg`` to the backend; False (counted, the error text kept) when it refuses it."""
        try:
            self.bus.send(msg, timeout=0.001)
        except (can.CanError, OSError, ValueError) as err:
            self.stats["tx_error"] += 1
            self.last_error = self.last_tx_error = f"{what}: {err}"
            return False
        self.stats["tx"] += 1
        return True

    def send(self, arbitration_id: int, data: bytes) -> bool:
        """Send one classic 11-bit data frame; False (and counted) when the backend refuses it."""
        msg = _data_frame(arbitration_id, data)
        try:  # _transmit written out: the hot path of every cycle
            self.bus.send(msg, timeout=0.001)
        except (can.CanError, OSError, ValueError) as err:
            self.stats["tx_error"] += 1
            self.last_error = self.last_tx_error = f"send 0x{arbitration_id:03X}: {err}"
            return False
        self.stats["tx"] += 1
        if self._echoes:
            self._sent_recently.append((arbitration_id, bytes(data)))
            self._sent_ids.add(arbitration_id)
        if self.listener is not None:  # a copy: the bus may have handed msg itself to a receiver (hil-inproc)
            seen = copy_message(msg)
            seen.timestamp = self._time_source() if self._time_source is not None else msg.timestamp
            seen.is_rx = False
            self.listener.on_message_received(seen)
        return True

    def send_message(self, msg: can.Message) -> bool:
        """Send a copy of any python-can message (error frames, remote frames: for fault injection); the
        caller may keep and resend ``msg`` (a bus such as hil-inproc hands the sent object to a receiver)."""
        return self._transmit(copy_message(msg), "send")

    def recv(self, timeout: float = 0.0) -> can.Message | None:
        """The next received frame, or None after ``timeout`` [s] (0: poll).

        Frames outside ``accept_ids`` (error frames always pass) are counted as ``rx_filtered`` and
        skipped; so are echoes of this FrameIO's own recent frames (``rx_own_echo``: udp_multicast
        hands a sender its own frames back).
        """
        deadline = None
        while True:
            try:
                msg = self.bus.recv(timeout=timeout)
            except (can.CanError, OSError, ValueError) as err:
                self._rx_fault(err)
                return None
            if msg is None:
                return None
            if self._take(msg):
                return msg
            if timeout:  # keep waiting for a wanted frame, up to the original timeout
                deadline = deadline or time.perf_counter() + timeout
                timeout = max(0.0, deadline - time.perf_counter())

    def drain(self) -> list[can.Message]:
        """Every frame received by now, oldest first, filtered, counted and stamped as :meth:`recv` does, in
        one call (a cycle's read): through the bus's own ``drain`` where it has one (hil-inproc: its whole
        queue at once), else :meth:`recv` until it returns None."""
        take_all = getattr(self.bus, "drain", None)
        if take_all is None:
            return recv_all(self.recv)
        try:
            frames = take_all()
        except (can.CanError, OSError, ValueError) as err:
            self._rx_fault(err)
            return []
        take = self._take
        return [msg for msg in frames if take(msg)]

    def _rx_fault(self, err: Exception) -> None:
        self.stats["rx_fault"] += 1
        self.last_error = f"recv: {err}"

    def _take(self, msg: can.Message) -> bool:
        """A frame from the backend: False (counted) when it is filtered out or our own echo, else counted,
        stamped on the loop's clock, shown to the listener, and True."""
        stats = self.stats
        if not msg.is_error_frame:
            arb = msg.arbitration_id
            if self.accept_ids is not None and arb not in self.accept_ids:
                stats["rx_filtered"] += 1
                return False
            if arb in self._sent_ids and (arb, bytes(msg.data)) in self._sent_recently:
                stats["rx_own_echo"] += 1
                return False
        stats["rx"] += 1
        if msg.is_error_frame:
            stats["rx_error_frames"] += 1
        if self._backend_offset is not None:
            self.last_backend_time = msg.timestamp - self._backend_offset
            if msg.arbitration_id == self.arrival_id and not msg.is_error_frame:
                self.last_arrival = self.last_backend_time
        if self._bus_time_offset is not None:
            msg.timestamp -= self._bus_time_offset
        elif self._time_source is not None:
            msg.timestamp = self._time_source()
        if self.listener is not None:
            self.listener.on_message_received(msg)
        return True

    def state(self) -> str:
        """The bus state as python-can reports it (``active``, ``passive``, ``error``/bus-off)."""
        try:
            return self.bus.state.name.lower()
        except (AttributeError, NotImplementedError, can.CanError, OSError):
            return "unknown"

    def shutdown(self) -> None:
        """Release the bus; safe to call twice."""
        try:
            self.bus.shutdown()
        except Exception:
            pass
