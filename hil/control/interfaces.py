"""The controller's state and command interfaces: what the hardware interface reads for it, and what it
returns to be written. Plain records of SI values; no bytes, no bus.
"""

from __future__ import annotations

from dataclasses import dataclass
from typing import TYPE_CHECKING

if TYPE_CHECKING:  # the records only pass through: control imports neither the codec nor cantools
    from hil.protocol import DriverStatus, EncoderSample


@dataclass(slots=True)
class Reading:
    """What one ``read`` found. Times [s] are on the loop's clock; angles [rad]; lengths [m]."""

    sample: EncoderSample | None = None
    theta: float = 0.0
    x: float = 0.0
    sample_time: float | None = None
    last_sample_time: float | None = None
    samples_new: int = 0
    samples_lost: int = 0
    status: DriverStatus | None = None
    status_time: float | None = None
    foreign_commands: int = 0
    bus_errors: int = 0
    bus_off: bool = False
    bus_error_text: str = ""
    tx_failures_in_row: int = 0
    tx_error_text: str = ""
    heartbeats: dict[str, float] | None = None


@dataclass(slots=True)
class Command:
    """What to write this cycle: voltage [V], enable, the counter of the sample it answers."""

    voltage: float
    enable: bool
    sample_ref: int = 0
