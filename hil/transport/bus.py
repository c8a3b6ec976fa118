"""Opening a python-can bus the way python-can's own tools do: :class:`BusOptions` -> ``can.Bus``.

Every command and suite opens its buses through :func:`hil.transport.open_frame_io`, which calls
:func:`open_bus` here; the command line builds the :class:`BusOptions` (``hil.cli.args``).
"""

from __future__ import annotations

import ast
import inspect
import re
from collections.abc import Sequence
from dataclasses import dataclass, field
from typing import Any

import can

from hil.errors import BusError
from hil.transport.inproc import INTERFACE as INPROC_INTERFACE


@dataclass(frozen=True)
class BusOptions:
    """Which bus to open, in python-can's terms: interface, channel, bitrate [bit/s], CAN FD and its
    data-phase bitrate [bit/s], whether to ignore python-can's config files and ``CAN_*`` variables,
    and extra backend keyword arguments."""

    interface: str | None = None
    channel: str | None = None
    bitrate: int | None = None
    fd: bool = False
    data_bitrate: int | None = None
    ignore_config: bool = False
    kwargs: dict[str, Any] = field(default_factory=dict)

    @classmethod
    def virtual(cls, channel: str) -> BusOptions:
        """python-can's in-process ``virtual`` bus on ``channel``, config files ignored."""
        return cls(interface="virtual", channel=channel, ignore_config=True)

    @classmethod
    def in_process(cls, channel: str) -> BusOptions:
        """The lean in-process bus (``hil-inproc``, :mod:`hil.transport.inproc`) on ``channel``, config ignored."""
        return cls(interface=INPROC_INTERFACE, channel=channel, ignore_config=True)

    @classmethod
    def simulated(cls, channel: str, *, lockstep: bool) -> BusOptions:
        """The bus rig and controller share in ``hil sim``: the lean in-process bus in lock-step (one thread,
        no copies), python-can's ``virtual`` in real time (its thread behaviour is the one measured there)."""
        return cls.in_process(channel) if lockstep else cls.virtual(channel)

    def describe(self) -> str:
        """``interface:channel`` for messages."""
        return f"{self.interface or '<config>'}:{self.channel or '<config>'}"


def parse_bus_kwargs(items: Sequence[str]) -> dict[str, Any]:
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


_READS_KWARGS = re.compile(r"kwargs\s*(\.get|\.pop|\[)|in\s+kwargs")


def check_bus_kwargs(interface: str | None, kwargs: dict[str, Any]) -> None:
    """:class:`BusError` for a ``--bus-kwargs`` key the backend would silently ignore.

    python-can backends take ``**kwargs`` and drop what they do not know, so ``foo=bar`` would pass
    unnoticed. A key is refused when it is neither a named parameter of the backend's ``__init__`` (or
    of ``BusABC``'s) nor read from ``kwargs`` by a backend that reads arbitrary keys (pcan, kvaser, ...:
    then every key is let through). Unknown or unloadable interfaces are left to ``can.Bus``.
    """
    if not kwargs or interface is None:
        return
    try:
        from can.interface import _get_class_for_interface

        cls = _get_class_for_interface(interface)
    except Exception:  # can.Bus reports a bad interface with its own message
        return
    known: set[str] = {"timing", "auto_reset"}  # read by can.util / can.Bus itself
    for klass in cls.__mro__:
        init = klass.__dict__.get("__init__")
        if init is None or klass is object:
            continue
        try:
            if _READS_KWARGS.search(inspect.getsource(init)):
                return
        except (OSError, TypeError):
            return
        known.update(n for n, prm in inspect.signature(init).parameters.items()
                     if prm.kind not in (prm.VAR_KEYWORD, prm.VAR_POSITIONAL))
    unknown = sorted(set(kwargs) - known)
    if unknown:
        raise BusError(f"--bus-kwargs {', '.join(unknown)}: not an argument of interface {interface} "
                       f"(it takes {', '.join(sorted(known - {'self'}))})")


def open_bus(options: BusOptions, *, can_filters: list[dict[str, int]] | None = None,
             receive_own_messages: bool = False) -> can.BusABC:
    """Open a python-can bus; :class:`BusError` with a clear message when it cannot be had.

    ``can_filters`` go to the backend only where they are kernel filters (socketcan); elsewhere the
    caller's :class:`hil.transport.FrameIO` filters (python-can's software filters make ``recv(timeout=0)``
    return None at the first frame they drop, which would end a drain of the queue early).
    """
    config: dict[str, Any] = dict(options.kwargs)
    if options.interface is not None:
        config["interface"] = options.interface
    if options.channel is not None:
        config["channel"] = options.channel
    if options.bitrate is not None:
        config["bitrate"] = options.bitrate
    if options.fd:
        config["fd"] = True
    if options.data_bitrate is not None:
        config["data_bitrate"] = options.data_bitrate
    if can_filters is not None and config.get("interface") == "socketcan":
        config["can_filters"] = can_filters
    config["receive_own_messages"] = receive_own_messages
    if options.interface is None and options.ignore_config:
        raise BusError("no --interface given (and --ignore-config forbids python-can's config files)")
    check_bus_kwargs(options.interface, options.kwargs)
    try:
        if config.get("interface") == INPROC_INTERFACE and INPROC_INTERFACE not in can.VALID_INTERFACES:
            # run from a source tree whose installed metadata predates the entry point: the same class
            from hil.transport.inproc import InProcessBus

            return InProcessBus(**{k: v for k, v in config.items() if k != "interface"})
        return can.Bus(ignore_config=options.ignore_config, **config)
    except (can.CanError, OSError, ValueError, ImportError, NotImplementedError, TypeError) as err:
        where = f"{config.get('interface', '<config>')}:{config.get('channel', '<config>')}"
        hint = ""
        if config.get("interface") == "socketcan":
            hint = (" (is the interface up? on Linux: tools/vcan-up for a virtual bus, or "
                    "'ip link set can0 up type can bitrate 1000000' for an adapter)")
        raise BusError(f"cannot open CAN bus {where}: {err}{hint}") from err
