"""``hil-inproc``: a lean in-process CAN bus, a python-can interface of its own.

python-can's ``virtual`` bus deep-copies every frame for every receiver and passes it through a
``queue.Queue`` (two locks per frame). This bus does neither: a sent :class:`can.Message` goes as it is
into a ``collections.deque`` (FIFO) per receiver. It is registered the way python-can registers
third-party interfaces, by the ``can.interface`` entry point in ``pyproject.toml``, so it opens as
``can.Bus(interface="hil-inproc", channel=...)``.

The frame contract (frames are immutable in practice):

- ``send(msg)`` hands ``msg`` over to the bus: it is stamped (``timestamp``, wall time [s]) and the
  first receiver gets that very object, every further receiver a copy of its own (a new Message with
  its own ``data``). A receiver may therefore change the frame it got (re-stamp it) without another
  receiver seeing it. The sender must not change a Message after sending it; sending the same object
  again delivers it again (python-can's cyclic tasks do that).
- Same process only; every bus on a channel sees every frame sent on it by the others (its own only
  with ``receive_own_messages``). Thread-safe: ``recv`` with a timeout blocks until a frame arrives.
- ``can_filters`` are honoured in software: ``recv`` skips frames that do not match and, unlike
  python-can's generic loop, keeps draining after one (``recv(0)`` is None only when no matching frame
  is queued); ``drain()`` returns every queued matching frame at once (a lock-step cycle's read).
- ``rx_queue_size`` > 0 bounds each receive queue: a full queue drops its oldest frame (a receive
  overrun), the sender never blocks. 0 (the default) is unbounded.
"""

from __future__ import annotations

import threading
import time
from collections import deque
from typing import Any

import can
from can.typechecking import CanFilters

INTERFACE = "hil-inproc"

_channels: dict[Any, tuple[InProcessBus, ...]] = {}
_channels_lock = threading.Lock()


def _copy(msg: can.Message) -> can.Message:
    """An independent copy of ``msg`` (a new Message and a new ``data``), by the constructor."""
    return can.Message(
        timestamp=msg.timestamp,
        arbitration_id=msg.arbitration_id,
        is_extended_id=msg.is_extended_id,
        is_remote_frame=msg.is_remote_frame,
        is_error_frame=msg.is_error_frame,
        channel=msg.channel,
        dlc=msg.dlc,
        data=bytearray(msg.data),
        is_fd=msg.is_fd,
        is_rx=True,
        bitrate_switch=msg.bitrate_switch,
        error_state_indicator=msg.error_state_indicator,
    )


class InProcessBus(can.BusABC):
    """A bus on in-process ``channel`` (any hashable name); see the module docstring for the contract.

    Parameters
    ----------
    channel : the channel's name; buses opened on the same name share frames.
    can_filters : python-can filters, applied in software by :meth:`recv`.
    receive_own_messages : also receive the frames this bus sends.
    rx_queue_size : frames a receive queue holds before it drops the oldest; 0: unbounded.
    fd : announce CAN FD (frames are passed on as they are either way).
    """

    def __init__(
        self,
        channel: Any = "hil-inproc",
        can_filters: CanFilters | None = None,
        *,
        receive_own_messages: bool = False,
        rx_queue_size: int = 0,
        fd: bool = False,
        **kwargs: Any,
    ) -> None:
        if rx_queue_size < 0:
            raise ValueError(f"rx_queue_size {rx_queue_size} < 0")
        self.channel = channel
        self.channel_info = f"in-process channel {channel!r}"
        self.receive_own_messages = receive_own_messages
        self._can_protocol = can.CanProtocol.CAN_FD if fd else can.CanProtocol.CAN_20
        self._queue: deque[can.Message] = deque(maxlen=rx_queue_size or None)
        self._cond = threading.Condition(threading.Lock())
        self._waiting = False
        self._peers: tuple[InProcessBus, ...] = ()
        super().__init__(channel=channel, can_filters=can_filters, **kwargs)
        with _channels_lock:
            _channels[channel] = (*_channels.get(channel, ()), self)
            self._refresh_peers(channel)

    @staticmethod
    def _refresh_peers(channel: Any) -> None:
        """Give every bus on ``channel`` the tuple of its receivers (called with the registry locked)."""
        members = _channels.get(channel, ())
        for bus in members:
            bus._peers = tuple(b for b in members if b is not bus or b.receive_own_messages)

    def _deliver(self, msg: can.Message) -> None:
        self._queue.append(msg)
        if self._waiting:
            with self._cond:
                self._cond.notify()

    def send(self, msg: can.Message, timeout: float | None = None) -> None:
        """Queue ``msg`` for every receiver on the channel (never blocks; ``timeout`` is not needed)."""
        if self._is_shutdown:
            raise can.CanOperationError("the bus is shut down")
        msg.timestamp = time.time()
        msg.channel = self.channel
        peers = self._peers
        if not peers:
            return
        peers[0]._deliver(msg)  # the first receiver takes the sent object itself, the others a copy
        for peer in peers[1:]:
            peer._deliver(_copy(msg))

    def recv(self, timeout: float | None = None) -> can.Message | None:
        """The next queued frame that passes the filters, waiting up to ``timeout`` [s] (None: forever)."""
        queue = self._queue
        filters = self._filters
        while queue:
            try:
                msg = queue.popleft()
            except IndexError:  # another thread took it
                break
            if filters is None or self._matches_filters(msg):
                return msg
        if self._is_shutdown:
            raise can.CanOperationError("the bus is shut down")
        if timeout is not None and timeout <= 0:
            return None
        return self._wait(timeout)

    def drain(self) -> list[can.Message]:
        """Every queued frame that passes the filters, oldest first, without waiting (``recv(0)`` until None,
        in one call); raises as :meth:`recv` does once the bus is shut down and nothing is queued."""
        queue = self._queue
        if not queue and self._is_shutdown:
            raise can.CanOperationError("the bus is shut down")
        out = []
        filtered = self._filters is not None
        while queue:
            try:
                msg = queue.popleft()
            except IndexError:  # another thread took it
                break
            if not filtered or self._matches_filters(msg):
                out.append(msg)
        return out

    def _wait(self, timeout: float | None) -> can.Message | None:
        deadline = None if timeout is None else time.monotonic() + timeout
        with self._cond:
            self._waiting = True
            try:
                while True:
                    while self._queue:
                        msg = self._queue.popleft()
                        if self._filters is None or self._matches_filters(msg):
                            return msg
                    if self._is_shutdown:
                        return None
                    left = None if deadline is None else deadline - time.monotonic()
                    if left is not None and left <= 0:
                        return None
                    self._cond.wait(left)
            finally:
                self._waiting = False

    def _recv_internal(self, timeout: float | None) -> tuple[can.Message | None, bool]:
        """python-can's backend hook: the next frame (filtered here), for callers of BusABC's machinery."""
        return self.recv(timeout), True

    def shutdown(self) -> None:
        """Leave the channel (frames still queued are dropped) and wake a waiting ``recv``; safe twice."""
        if self._is_shutdown:
            return
        with _channels_lock:
            rest = tuple(b for b in _channels.get(self.channel, ()) if b is not self)
            if rest:
                _channels[self.channel] = rest
            else:
                _channels.pop(self.channel, None)
            self._refresh_peers(self.channel)
        self._peers = ()
        super().shutdown()
        with self._cond:
            self._queue.clear()
            self._cond.notify_all()
