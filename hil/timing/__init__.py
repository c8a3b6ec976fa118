"""Time and scheduling: clocks (real, simulated), the fixed-rate runner, and the loop's tuning."""

from hil.timing.clock import Clock, RealClock, SimClock, wall_offset
from hil.timing.runner import LoopTiming, phase_lock, run_fixed_rate
from hil.timing.tuning import (
    BEST_TUNING,
    Tuning,
    TuningError,
    set_affinity,
    set_fifo,
    set_timer_slack,
    timer_slack_ns,
    tuned,
)

__all__ = [
    "BEST_TUNING",
    "Clock",
    "LoopTiming",
    "RealClock",
    "SimClock",
    "Tuning",
    "TuningError",
    "phase_lock",
    "run_fixed_rate",
    "set_affinity",
    "set_fifo",
    "set_timer_slack",
    "timer_slack_ns",
    "tuned",
    "wall_offset",
]
