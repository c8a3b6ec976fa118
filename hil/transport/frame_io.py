"""Transport: opening a python-can bus the way python-can's own tools do, and a narrow frame I/O on it.

``add_bus_arguments`` / ``bus_from_args`` give every command the same options (``-i/--interface``,
``-c/--channel``, ``-b/--bitrate``, ``--fd``, ``--data-bitrate``, ``--bus-kwargs k=v``,
``--ignore-config``). :class:`FrameIO` is the only thing the nodes and the controller see of a bus:
``send(id, data) -> bool`` and ``recv(timeout) -> can.Message | None`` (its ``timestamp`` re-stamped on
the caller's clock). It never raises in the real-time path: errors are counted and reported as status
values.
"""

from __future__ import annotations

import argparse
import ast
import time
from collections import Counter, deque
from typing import Any

import can

from hil.errors import BusError


def add_bus_arguments(parser: argparse.ArgumentParser, *, default_interface: str | None = None,
                      default_channel: str | None = None) -> None:
    """Add python-can-style bus options to ``parser``."""
    g = parser.add_argument_group("CAN bus (python-can conventions)")
    g.add_argument("-i", "--interface", default=default_interface,
                   help="python-can interface: socketcan, virtual, slcan, pcan, kvaser, gs_usb, udp_multicast, ...")
    g.add_argument("-c", "--channel", default=default_channel, help="channel, e.g. vcan0, can0, /dev/ttyACM0")
    g.add_argument("-b", "--bitrate", type=int, default=None, help="bitrate [bit/s] where the backend sets it")
    g.add_argument("--fd", action="store_true", help="CAN FD")
    g.add_argument("--data-bitrate", type=int, default=None, help="CAN FD data-phase bitrate [bit/s]")
    g.add_argument("--bus-kwargs", metavar="KEY=VALUE", action="append", default=[],
                   help="extra backend arguments (repeatable); values are Python literals or strings")
    g.add_argument("--ignore-config", action="store_true",
                   help="ignore python-can config files and CAN_* variables (hermetic runs)")


def parse_bus_kwargs(items: list[str]) -> dict[str, Any]:
    """``["a=1", "b=x"]`` -> ``{"a": 1, "b": "x"}``; :class:`BusError` on a malformed item."""
    out: dict[str, Any] = {}
    for item in items:
        key, sep, raw = item.partition("=")
        if not sep or not key.strip():
            raise BusError(f"--bus-kwargs {item!r}: expected KEY=VALUE")
        try:
            out[key.strip()] = ast.literal_eval(raw)
        except (ValueError, SyntaxError):
            out[key.strip()] = raw
    return out


def open_bus(
    interface: str | None,
    channel: str | None,
    *,
    bitrate: int | None = None,
    fd: bool = False,
    data_bitrate: int | None = None,
    ignore_config: bool = False,
    receive_own_messages: bool = False,
    can_filters: list[dict[str, int]] | None = None,
    **kwargs: Any,
) -> can.BusABC:
    """Open a python-can bus; :class:`BusError` with a clear message when it cannot be had."""
    config: dict[str, Any] = dict(kwargs)
    if interface is not None:
        config["interface"] = interface
    if channel is not None:
        config["channel"] = channel
    if bitrate is not None:
        config["bitrate"] = bitrate
    if fd:
        config["fd"] = True
    if data_bitrate is not None:
        config["data_bitrate"] = data_bitrate
    if can_filters is not None and config.get("interface") == "socketcan":
        # kernel filters; elsewhere FrameIO filters (python-can's software filters make recv(timeout=0)
        # return None at the first frame they drop, which would end a drain of the queue early)
        config["can_filters"] = can_filters
    config["receive_own_messages"] = receive_own_messages
    if interface is None and ignore_config:
        raise BusError("no --interface given (and --ignore-config forbids python-can's config files)")
    try:
        return can.Bus(ignore_config=ignore_config, **config)
    except (can.CanError, OSError, ValueError, ImportError, NotImplementedError, TypeError) as err:
        where = f"{config.get('interface', '<config>')}:{config.get('channel', '<config>')}"
        hint = ""
        if config.get("interface") == "socketcan":
            hint = (" (is the interface up? on Linux: tools/vcan-up for a virtual bus, or "
                    "'ip link set can0 up type can bitrate 1000000' for an adapter)")
        raise BusError(f"cannot open CAN bus {where}: {err}{hint}") from err


def bus_from_args(args: argparse.Namespace, *, can_filters: list[dict[str, int]] | None = None,
                  receive_own_messages: bool = False) -> can.BusABC:
    """Open the bus described by :func:`add_bus_arguments` options."""
    return open_bus(
        args.interface, args.channel, bitrate=args.bitrate, fd=args.fd, data_bitrate=args.data_bitrate,
        ignore_config=args.ignore_config, receive_own_messages=receive_own_messages,
        can_filters=can_filters, **parse_bus_kwargs(args.bus_kwargs),
    )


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


def wall_offset(now: Any) -> float:
    """Wall time (``time.time``, the stamp python-can backends give) minus ``now()`` [s], best of 5 reads."""
    best, offset = float("inf"), 0.0
    for _ in range(5):
        a = now()
        w = time.time()
        b = now()
        if b - a < best:
            best, offset = b - a, w - (a + b) / 2
    return offset


def filter_ids(filters: list[dict[str, int]]) -> set[int]:
    """The exact IDs of :func:`id_filters` filters."""
    return {f["can_id"] for f in filters}


def id_filters(ids: list[int]) -> list[dict[str, int]]:
    """Exact-match python-can filters (kernel filters on socketcan) for 11-bit ``ids``."""
    return [{"can_id": i, "can_mask": 0x7FF, "extended": False} for i in sorted(set(ids))]


class _WireMessage(can.Message):
    """A ``can.Message`` whose deep copy is a plain constructor call.

    python-can's ``virtual`` bus deep-copies every frame per receiver; the generic ``deepcopy`` of a
    Message costs most of a send. The copy made here is just as independent (a new Message, a new
    bytearray) and four times cheaper. Real backends never copy, so nothing changes for them.
    """

    __slots__ = ()

    def __deepcopy__(self, memo: dict) -> can.Message:
        return can.Message(
            timestamp=self.timestamp, arbitration_id=self.arbitration_id, is_extended_id=self.is_extended_id,
            is_remote_frame=self.is_remote_frame, is_error_frame=self.is_error_frame, channel=self.channel,
            dlc=self.dlc, data=self.data, is_fd=self.is_fd, is_rx=self.is_rx, bitrate_switch=self.bitrate_switch,
            error_state_indicator=self.error_state_indicator,
        )


class FrameIO:
    """Frames in and out of one python-can bus, with counters; never raises from send/recv.

    ``stats`` counts ``tx``, ``tx_error``, ``rx``, ``rx_error_frames`` and ``rx_fault`` (the backend
    failed during receive); ``last_error`` keeps the last backend error text, ``last_tx_error`` the
    last of a send. Received frames are
    stamped on the loop's clock: with ``bus_time_offset`` (wall time minus loop-clock time, for a real
    clock) the backend's own receive stamp is moved onto the loop clock, so a frame's age is real
    (socketcan stamps in the kernel at arrival); otherwise, with ``time_source`` (a simulated clock),
    the frame is stamped with that clock's time when it is read.
    """

    def __init__(self, bus: can.BusABC, *, time_source: Any = None, listener: can.Listener | None = None,
                 bus_time_offset: float | None = None, accept_ids: set[int] | None = None) -> None:
        self.bus = bus
        self.accept_ids = accept_ids
        self._sent_recently: deque[tuple[int, bytes]] = deque(maxlen=16)
        self._sent_ids: set[int] = set()  # only frames on these IDs can be our own echoes
        self.stats: Counter[str] = Counter()
        self.last_error: str | None = None
        self.last_tx_error: str | None = None
        self._time_source = time_source
        self._bus_time_offset = bus_time_offset
        self.listener = listener  # e.g. a can.Logger: sees every frame sent and received here

    def send(self, arbitration_id: int, data: bytes) -> bool:
        """Send one classic 11-bit data frame; False (and counted) when the backend refuses it."""
        msg = _WireMessage(arbitration_id=arbitration_id, data=data, is_extended_id=False)
        try:
            self.bus.send(msg, timeout=0.001)
        except (can.CanError, OSError, ValueError) as err:
            self.stats["tx_error"] += 1
            self.last_error = self.last_tx_error = f"send 0x{arbitration_id:03X}: {err}"
            return False
        self.stats["tx"] += 1
        self._sent_recently.append((arbitration_id, bytes(data)))
        self._sent_ids.add(arbitration_id)
        if self.listener is not None:
            msg.timestamp = self._time_source() if self._time_source is not None else msg.timestamp
            msg.is_rx = False
            self.listener.on_message_received(msg)
        return True

    def send_message(self, msg: can.Message) -> bool:
        """Send any python-can message as it is (error frames, remote frames: for fault injection)."""
        try:
            self.bus.send(msg, timeout=0.001)
        except (can.CanError, OSError, ValueError) as err:
            self.stats["tx_error"] += 1
            self.last_error = self.last_tx_error = f"send: {err}"
            return False
        self.stats["tx"] += 1
        return True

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
                self.stats["rx_fault"] += 1
                self.last_error = f"recv: {err}"
                return None
            if msg is None:
                return None
            if not msg.is_error_frame:
                if self.accept_ids is not None and msg.arbitration_id not in self.accept_ids:
                    self.stats["rx_filtered"] += 1
                elif msg.arbitration_id in self._sent_ids and \
                        (msg.arbitration_id, bytes(msg.data)) in self._sent_recently:
                    self.stats["rx_own_echo"] += 1
                else:
                    break
            else:
                break
            if timeout:  # keep waiting for a wanted frame, up to the original timeout
                deadline = deadline or time.perf_counter() + timeout
                timeout = max(0.0, deadline - time.perf_counter())
        self.stats["rx"] += 1
        if msg.is_error_frame:
            self.stats["rx_error_frames"] += 1
        if self._bus_time_offset is not None:
            msg.timestamp -= self._bus_time_offset
        elif self._time_source is not None:
            msg.timestamp = self._time_source()
        if self.listener is not None:
            self.listener.on_message_received(msg)
        return msg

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
