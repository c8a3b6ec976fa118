"""Transport: frames in and out of a python-can bus. Knows CAN frames, not what is in them.

:func:`open_frame_io` is the one way every command, suite and the rig open a bus: it opens it
(:func:`open_bus`, python-can's conventions), installs kernel filters where the backend has them, and
wraps it in a :class:`FrameIO` that filters, drops its own echoes and stamps frames on the caller's clock.
"""

from __future__ import annotations

from collections.abc import Callable, Iterable

import can

from hil.timing.clock import wall_offset
from hil.transport.bus import BusOptions, open_bus, parse_bus_kwargs
from hil.transport.frame_io import FrameIO, describe_error_frame, id_filters, recv_all


def open_frame_io(options: BusOptions, now: Callable[[], float], *, accept: Iterable[int] | None = None,
                  backend_stamps: bool = False, keep_backend_time: bool = False, arrival_id: int | None = None,
                  listener: can.Listener | None = None) -> FrameIO:
    """Open the bus of ``options`` and wrap it for a process whose clock is ``now()`` [s].

    Parameters
    ----------
    accept : the IDs this side takes (``hil.protocol.ids``): kernel filters where the backend has them,
        and the FrameIO's own filter everywhere; None takes every frame.
    backend_stamps : received frames carry the backend's receive stamp moved onto ``now``'s clock (a real
        clock against a bus: a frame's age is then real); otherwise they are stamped when read.
    keep_backend_time : keep the backend's stamp beside the read stamp (``FrameIO.last_backend_time``,
        and ``last_arrival`` for ``arrival_id``).
    listener : sees every frame sent and received (a ``can.Logger``, a frame recorder).
    """
    ids = None if accept is None else frozenset(accept)
    bus = open_bus(options, can_filters=None if ids is None else id_filters(ids))
    offset = wall_offset(now) if (backend_stamps or keep_backend_time) else None
    return FrameIO(bus, time_source=now, listener=listener, bus_time_offset=offset if backend_stamps else None,
                   accept_ids=ids, backend_offset=offset if keep_backend_time else None, arrival_id=arrival_id)


__all__ = ["BusOptions", "FrameIO", "describe_error_frame", "id_filters", "open_bus", "open_frame_io",
           "parse_bus_kwargs", "recv_all"]
