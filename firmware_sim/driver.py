"""The motor driver's firmware logic: command checks, watchdog, clamp, latched faults. No bus, no clock.

Rules (the DBC's MotorCommand comment):
- A command counts only when the frame decoded (length, CRC) and its 4-bit counter advanced by
  1..``counter_max_gap``; a repeat or a larger jump is rejected (a jump resynchronises the counter).
- After power-up, a watchdog trip or a fault the driver must be re-armed by an ``Enable=0`` command
  before it obeys ``Enable=1`` again.
- No valid command within ``watchdog`` seconds while enabled: 0 V, disabled, WatchdogTripped.
- The voltage is clamped to +-``v_limit``; at an end stop, voltage driving further into it is cut.
"""

from __future__ import annotations

from dataclasses import dataclass, field

from hil.params import Driver
from hil.protocol import MotorCommand, RollingCounter


@dataclass
class MotorDriver:
    """State of the driver firmware; times are seconds on the rig's clock."""

    params: Driver
    enabled: bool = False
    needs_rearm: bool = True
    watchdog_tripped: bool = False
    fault_latched: bool = False
    clamped: bool = False
    voltage_cmd: float = 0.0
    last_valid: float | None = None
    rejected: int = 0
    accepted: int = 0
    trips: int = 0
    counter: RollingCounter = field(default_factory=lambda: RollingCounter(bits=4, follow_jumps=True))

    def __post_init__(self) -> None:
        self.counter.max_gap = self.params.counter_max_gap

    def on_command(self, cmd: MotorCommand, now: float) -> str:
        """Take a decoded command at time ``now``; returns ``ok`` or the rejection reason."""
        verdict = self.counter.check(cmd.counter)  # a jump resynchronises; that frame still does not count
        if verdict != "ok":
            self.rejected += 1
            return f"bad_counter_{verdict}"
        self.accepted += 1
        self.last_valid = now
        if not cmd.enable:
            self.enabled = False
            self.needs_rearm = False
            self.watchdog_tripped = False
            self.fault_latched = False
            self.voltage_cmd = 0.0
            self.clamped = False
            return "ok"
        if self.needs_rearm:
            self.enabled = False
            self.voltage_cmd = 0.0
            return "ok"
        self.enabled = True
        limit = self.params.v_limit
        self.clamped = abs(cmd.voltage) > limit
        self.voltage_cmd = max(-limit, min(limit, cmd.voltage))
        return "ok"

    def on_rejected_frame(self) -> None:
        """A frame on the command ID that failed to decode (length, CRC)."""
        self.rejected += 1

    def fault(self) -> None:
        """Latch a driver fault (over-current, over-temperature, an injected fault): 0 V until re-armed."""
        self.fault_latched = True
        self._disable()

    def _disable(self) -> None:
        self.enabled = False
        self.needs_rearm = True
        self.voltage_cmd = 0.0

    def tick(self, now: float) -> None:
        """Run the watchdog at time ``now``."""
        if self.enabled and self.last_valid is not None and now - self.last_valid > self.params.watchdog:
            self.watchdog_tripped = True
            self.trips += 1
            self.counter.reset()
            self._disable()

    def output(self, at_stop: int = 0) -> float:
        """The voltage [V] the power stage applies now; ``at_stop`` is -1/0/+1 from the end-stop switches."""
        if not self.enabled:
            return 0.0
        v = self.voltage_cmd
        if at_stop and v * at_stop > 0:
            return 0.0
        return v
