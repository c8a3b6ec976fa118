"""The simulated rig: plant + encoder node + motor driver node on one FrameIO, driven by passed-in time.

``tick(now)`` integrates the physics up to ``now`` under the voltage the driver applies, then lets each
node send what is due; ``handle(frame, now)`` integrates up to the frame's arrival and hands it to the
driver, so a command acts from the moment it arrives. ``run_realtime`` is the rig's own loop for a
real bus; the lock-step orchestrator in :mod:`hil.app.sim` calls ``tick`` and ``poll`` directly.
"""

from __future__ import annotations

import random
import time
from collections.abc import Callable
from typing import Any

import can

from firmware_sim.driver import MotorDriver
from firmware_sim.faults import Fault, FaultyIO
from firmware_sim.nodes import DriverNode, EncoderNode
from firmware_sim.plant import Plant
from hil.params import RigParams
from hil.protocol import Codec, default_codec
from hil.transport import FrameIO


class Rig:
    """The whole simulated rig on one bus. Times [s] are on the caller's clock."""

    def __init__(
        self,
        p: RigParams,
        io: FrameIO,
        *,
        codec: Codec | None = None,
        theta0: float = 0.0,
        x0: float = 0.0,
        disturbance_std: float = 0.0,
        seed: int = 0,
        t0: float = 0.0,
        faults: list[Fault] | None = None,
        hold: str = "off",
    ) -> None:
        self.p = p
        self.codec = codec or default_codec()
        self.faults = FaultyIO(io, faults, now=lambda: self.plant.s.t, seed=seed, codec=self.codec,
                               encoder_period=1.0 / p.encoders.rate) if faults else None
        self.io = self.faults or io
        # four RK4 substeps per encoder period (0.25 ms at 1 kHz), at most 2 ms (plenty for poles of tens
        # of rad/s; the armature current is integrated exactly over each substep in any case)
        self.plant = Plant(p, theta0=theta0, x0=x0, max_step=min(2e-3, 0.25 / p.encoders.rate))
        self.plant.s.t = t0
        self.driver = MotorDriver(p.driver)
        self.encoder_node = EncoderNode(self.io, self.codec, p.encoders)
        self.driver_node = DriverNode(self.io, self.codec, self.driver)
        if self.faults is not None:
            self.faults.attach(self)
        for periodic in (self.encoder_node.sample_due, self.encoder_node.heartbeat_due,
                         self.driver_node.status_due, self.driver_node.heartbeat_due):
            periodic.restart(t0)
        self.due = t0  # :meth:`next_due`, kept up to date by :meth:`tick` and :meth:`reschedule`
        self.disturbance_std = disturbance_std
        self._rng = random.Random(seed)
        self._disturbance = 0.0
        self.on_sample: Callable[[float], None] | None = None
        if hold not in HOLD_MODES:
            raise ValueError(f"hold must be one of {', '.join(HOLD_MODES)}, got {hold!r}")
        self.hold = hold
        self.theta_hold = theta0
        self.held = hold != "off"
        self.releases = 0
        self.stalls: list[float] = []  # host stalls the rig's own clock paused through [s] (run_realtime)
        # per accepted command: from the instant of the sample it answers (its SampleRef) to the moment the
        # driver took it [s]; the sensor-to-actuator delay as the rig sees it
        self.command_delays: list[float] = []

    @property
    def t(self) -> float:
        """The plant's time [s]."""
        return self.plant.s.t

    def _update_hold(self) -> None:
        """The simulated assistant: holds the pendulum still at theta0 until the driver is enabled.

        ``start``: only until the first enable; ``always``: also whenever the driver is disabled again
        (a catcher that puts the pendulum back upright where the cart is, so a restarted controller can
        take over again).
        """
        if self.held and self.driver.enabled:
            self.held = False
            self.releases += 1
        elif not self.held and self.hold == "always" and not self.driver.enabled:
            self.held = True
        if self.held:
            s = self.plant.s
            s.theta, s.theta_dot, s.x_dot = self.theta_hold, 0.0, 0.0

    def advance_to(self, now: float) -> None:
        """Integrate the physics up to ``now`` [s] with the driver's present output."""
        s = self.plant.s
        dt = now - s.t
        if self.hold != "off":
            self._update_hold()
        if dt > 0 and self.held:
            s.t = now
        elif dt > 0:
            self.plant.advance(dt, self.driver.output(s.at_stop), self._disturbance)
            s.t = now  # no drift from summing substeps

    def tick(self, now: float) -> None:
        """Advance to ``now``, run the driver's watchdog and send every frame that is due."""
        self.advance_to(now)
        s = self.plant.s
        enc, drv = self.encoder_node, self.driver_node
        drv.tick(now, s.current, s.at_stop, s.current_limited)
        if enc.tick(now, s.x, s.theta):
            if self.faults is not None:
                self.faults.on_period()
            if self.disturbance_std > 0:
                self._disturbance = self._rng.gauss(0.0, self.disturbance_std)
            if self.on_sample is not None:
                self.on_sample(now)
        self.reschedule()

    def handle(self, frame: can.Message, now: float) -> str:
        """A received frame at ``now``: integrate up to it, then let the driver node take it."""
        self.advance_to(now)
        verdict = self.driver_node.on_frame(frame, now)
        if verdict == "ok":
            sampled = self.encoder_node.sample_times[self.driver_node.last_command.sample_ref]  # type: ignore[union-attr]
            if sampled == sampled:  # NaN before that counter value was ever sent
                self.command_delays.append(now - sampled)
        return verdict

    def poll(self, now: float) -> int:
        """Take every frame waiting on the bus at ``now``; returns how many."""
        n = 0
        while (frame := self.io.recv(0.0)) is not None:
            self.handle(frame, now)
            n += 1
        return n

    def next_due(self) -> float:
        """The earliest time a node has something to send [s] (:attr:`due`)."""
        return self.due

    def reschedule(self) -> None:
        """Take in due times set from outside (a node's ``Periodic.restart``) into :attr:`due`."""
        enc, drv = self.encoder_node, self.driver_node
        self.due = min(enc.sample_due.next, enc.heartbeat_due.next, drv.status_due.next, drv.heartbeat_due.next)

    def stats(self) -> dict[str, Any]:
        """Frames sent and received per kind, driver counters, plant events."""
        return {
            "sent": dict(self.encoder_node.sent + self.driver_node.sent),
            "received": dict(self.driver_node.stats),
            "driver": {"accepted": self.driver.accepted, "rejected": self.driver.rejected,
                       "watchdog_trips": self.driver.trips, "enabled": self.driver.enabled},
            "end_stop_impacts": self.plant.s.impacts,
            "held": self.held, "hold_releases": self.releases,
            "host_stalls": {"count": len(self.stalls), "max_s": max(self.stalls, default=0.0)},
            "io": dict(self.io.stats),
            "faults_injected": dict(self.faults.injected) if self.faults is not None else {},
        }


HOLD_MODES = ("off", "start", "always")


class StallCompensatedClock:
    """The simulated rig's time: a real clock that pauses through stalls of the simulating host.

    The rig's loop reads the time at least every few milliseconds; a gap over ``max_gap`` [s] between
    two :meth:`now` calls means the host did not run the process at all (a VM stall). A real rig
    would not have paused, but a simulated one did not simulate that time either, so instead of
    integrating it in one lump (and tripping its own watchdog on a command stream that was frozen
    with it), its clock skips all of the gap beyond ``max_gap``. Each such gap is recorded.
    """

    def __init__(self, clock: Any, max_gap: float = 0.005) -> None:
        self.clock = clock
        self.max_gap = max_gap
        self.offset = 0.0
        self.stalls: list[float] = []
        self._last = clock.now()

    def now(self) -> float:
        """Compensated time [s]; monotonic; a gap since the last call over ``max_gap`` is cut to it."""
        raw = self.clock.now()
        gap = raw - self._last
        if gap > self.max_gap:
            self.offset += gap - self.max_gap
            self.stalls.append(gap)
        self._last = raw
        return raw - self.offset


def run_realtime(rig: Rig, clock: Any, *, until: float | None = None, should_stop: Callable[[], bool] = lambda: False,
                 rx_wait_max: float | None = None, max_gap: float = 0.005) -> None:
    """The rig's own loop on a real bus: wake for each frame or the next due send, whichever is first.

    ``clock`` has ``now()``; waiting happens inside the bus's ``recv(timeout)``, never longer than
    ``rx_wait_max`` (default ``max_gap / 2``, so an idle wait is never taken for a stall). The rig runs
    on a :class:`StallCompensatedClock` over ``clock`` (``max_gap``);
    the stalls it paused through end up in ``rig.stalls``. ``until`` is on ``clock``.
    """
    if rx_wait_max is None:
        rx_wait_max = max_gap / 2
    comp = StallCompensatedClock(clock, max_gap=max_gap)
    comp.offset = clock.now() - rig.t  # continue from the rig's own time
    comp.stalls = rig.stalls
    while not should_stop():
        if until is not None and clock.now() >= until:
            return
        now = comp.now()
        wait = min(max(0.0, rig.next_due() - now), rx_wait_max)
        faults = rig.io.stats["rx_fault"]
        frame = rig.io.recv(wait)
        if frame is None and rig.io.stats["rx_fault"] != faults:
            time.sleep(wait)  # a failing bus (interface down, adapter gone) returns at once: do not spin on it
        now = comp.now()
        if frame is not None:
            rig.handle(frame, now)
        if now >= rig.next_due():
            rig.tick(now)
