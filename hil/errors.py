"""The project's small exception tree; each subclasses the built-in it refines.

Inside the real-time path nothing raises: cycles return status values. These are for set-up
(configuration, design, opening a bus) and for the protocol codec, whose callers count and drop.
"""


class HilError(Exception):
    """Base of every pendulum-hil error."""


class ParamsError(HilError, ValueError):
    """A parameter file or override is wrong; the message names the key."""


class DesignError(HilError, ValueError):
    """A controller design that must not be run (uncontrollable, unobservable, unstable)."""


class BusError(HilError, OSError):
    """A CAN bus cannot be opened or has failed (missing interface, bus-off, interface down)."""


class ProtocolError(HilError, ValueError):
    """A frame cannot be encoded or decoded; ``reason`` is a short counter key."""

    def __init__(self, message: str, reason: str) -> None:
        super().__init__(message)
        self.reason = reason
