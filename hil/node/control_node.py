"""The controller process's cycle: read -> update -> write on a :class:`RigInterface`, with telemetry.

Used alike by ``hil run`` (real clock, any bus) and ``hil sim`` (virtual bus, real or simulated clock).
``safe_stop`` sends 0 V / disable; it is what every exit path calls.
"""

from __future__ import annotations

import time
from collections.abc import Callable

from hil.control.controller import Controller, Mode
from hil.node.rig_io import RigInterface
from hil.node.telemetry import Telemetry
from hil.protocol import Heartbeat, NodeState

_NAN = float("nan")
_NODE_STATE = {Mode.IDLE: NodeState.IDLE, Mode.ARMED: NodeState.ARMED, Mode.BALANCING: NodeState.ACTIVE,
               Mode.STOPPED: NodeState.STOPPED, Mode.FAULT: NodeState.FAULT,
               Mode.SWING_UP: NodeState.ACTIVE}  # swinging up drives the motor: ACTIVE on the bus


class ControlNode:
    """One controller on one bus; ``cycle(t, dt)`` is a whole control period's work."""

    def __init__(self, rig: RigInterface, controller: Controller, *, heartbeat_period: float = 0.1,
                 timer: Callable[[], float] = time.perf_counter, record: bool = True,
                 simulated_time: bool = False, telemetry: Telemetry | None = None) -> None:
        self.rig = rig
        self.ctl = controller
        # default: the last DEFAULT_WINDOW_S of the loop in memory, no file
        self.telemetry = telemetry if telemetry is not None else Telemetry.open(None, period=controller.design.dt)
        self.heartbeat_period = heartbeat_period
        self._next_heartbeat: float | None = None
        self._hb_counter = 0
        self.timer = timer
        self.record = record
        # on a simulated clock no time passes while the cycle computes: the read's duration (which ages the
        # sample the controller uses) is 0, not the CPU's, or a lock-step run would depend on the host's speed
        self.simulated_time = simulated_time

    def cycle(self, t: float, dt: float) -> Mode:
        """Read the bus, estimate and supervise, compute the command, write it; returns the mode."""
        timer = self.timer
        c0 = timer()
        r = self.rig.read(t)
        c1 = timer()
        ctl = self.ctl
        read_time = 0.0 if self.simulated_time else c1 - c0  # [s] on the loop's clock
        cmd = ctl.update(t, dt, r, read_time, timer, c1)  # positional: the hot path
        t_estimate, t_control = ctl.stage_times
        c3 = ctl.stage_end
        self.rig.write(t, cmd.voltage, cmd.enable, cmd.sample_ref)
        c4 = timer()
        if self._next_heartbeat is None or t >= self._next_heartbeat:
            self.rig.send_heartbeat(Heartbeat("hil", _NODE_STATE[ctl.mode], self._hb_counter))
            self._hb_counter = (self._hb_counter + 1) % 256
            self._next_heartbeat = t + self.heartbeat_period
        if self.record:
            est = ctl.state  # the swing observer's while swinging, else the Kalman filter's
            sample, stamp = r.sample, r.sample_time
            theta, x, counter = (r.theta, r.x, sample.counter) if sample is not None else (_NAN, _NAN, -1)
            # age at use: from the frame's receive stamp to the end of read, on the loop's clock
            age = t + read_time - stamp if stamp is not None else _NAN
            self.telemetry.append((
                t, int(ctl.mode), theta, x, est[0], est[1], est[2], est[3], cmd.voltage, float(cmd.enable),
                counter, age, c1 - c0, t_estimate, t_control, c4 - c3,
            ))
        return ctl.mode

    def safe_stop(self, t: float, reason: str = "stop requested", repeats: int = 3) -> None:
        """Stop (unless already faulted) and send 0 V / disable ``repeats`` times."""
        self.ctl.stop(reason)
        for _ in range(repeats):
            self.rig.write(t, 0.0, False, self.ctl.last_sample_ref)
        self.rig.send_heartbeat(Heartbeat("hil", _NODE_STATE[self.ctl.mode], self._hb_counter))
