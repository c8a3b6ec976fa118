"""The experiment programme of ``hil identify``, with the pendulum hanging: pure, clocked by the caller.

:class:`Experiments` turns each new reading (time [s], cart position [m], pendulum angle [rad]) into one
command (voltage [V], enable). Its segments, each preceded by a re-centring of the cart (a simple
position loop):

- ``ramp+``/``ramp-``: a slow voltage ramp from rest until the cart breaks loose (stiction), then coasting;
- ``step±A``: voltage steps at several amplitudes A in both directions, then 0 V to coast (inertia, force
  per volt, viscous and dry friction separate by amplitude);
- ``prbs``: a pseudo-random binary voltage around a weak position loop (held-out validation data);
- ``swing``: a square wave at the pendulum's expected frequency, then 0 V while the pendulum swings freely
  (frequency -> centre of mass and inertia, decay -> pivot friction).

Safety, by construction: every command is clamped to ``v_max``; a segment ends early when the cart passes
the guard (``guard`` of ``x_max``); the whole programme stops at 0 V and disabled, never to re-enable, on
any breach: |x| > ``x_max``, a swing over ``swing_max``, encoder data older than ``stale``, total time over
``t_max``, a driver fault, or :meth:`Experiments.stop` (Ctrl-C).
"""

from __future__ import annotations

import math
import random
from collections import deque
from collections.abc import Callable
from dataclasses import dataclass

from hil.params import RigParams

SETTLE_S = 0.5  # disabled at the start (the driver needs Enable=0 first), rest angle measured
RECENTRE_TOL_M = 0.02  # re-centred within this, at rest
RECENTRE_TIMEOUT_S = 3.0
RECENTRE_GAIN = (40.0, 4.0)  # V/m, V/(m/s)
SWING_DAMPING = 15.0  # V/rad: the cart damps the pendulum's swing while it re-centres (moves with the swing)
QUIET_SWING = (0.05, 0.3)  # re-centred means also a pendulum within this [rad] and this speed [rad/s]


@dataclass(frozen=True)
class Safety:
    """Soft limits: travel x_max [m], voltage v_max [V], total time t_max [s], pendulum swing from hanging
    swing_max [rad], encoder data age stale [s]; guard: the fraction of x_max where a segment ends early."""

    x_max: float = 0.25
    v_max: float = 5.0
    t_max: float = 60.0
    swing_max: float = 1.3
    stale: float = 0.05
    guard: float = 0.6

    @classmethod
    def from_params(cls, p: RigParams, **changes: float) -> Safety:
        """Limits inside the rig's: travel within ``limits.x_max``, voltage within the driver's."""
        base = cls(x_max=min(cls.x_max, p.limits.x_max), v_max=min(cls.v_max, p.driver.v_limit))
        return base if not changes else cls(**{**base.__dict__, **changes})


@dataclass(frozen=True)
class Segment:
    """One experiment: name, length [s], and its voltage [V] as a function of (time since start [s],
    cart position [m], cart speed [m/s]); a ramp ends ``coast`` s after the cart broke loose."""

    name: str
    duration: float
    program: Callable[[float, float, float], float]
    ramp: bool = False
    guarded: bool = True  # ends early at the guard (the free swing does not: its own limits hold it)


def pendulum_frequency(p: RigParams) -> float:
    """Small-swing angular frequency [rad/s] of the hanging pendulum by ``p``: sqrt(m g l / (J + m l^2))."""
    cp = p.cartpole
    return math.sqrt(cp.m * cp.g * cp.l / (cp.J + cp.m * cp.l**2))


# the free decay [s]: long enough for the swing's amplitude to fall by more than half, so that the decay's
# shape (viscous: in proportion to the amplitude; dry: by a constant step a swing) tells the pivot's two
# frictions apart. 8 s left them trading off (-28 % / +81 % on docs/identify.md's hidden rig), 20 s gives
# +0.1 % / -0.6 % and keeps the experiments at 52 s of rig time (the issue asks <= 60 s)
DECAY_S = 20.0


def plan(p: RigParams, safety: Safety, *, amplitudes: tuple[float, ...] = (1.5, 3.0, 4.5), step_on: float = 0.4,
         step_off: float = 0.5, ramp_rate: float = 1.0, decay: float = DECAY_S, seed: int = 1) -> list[Segment]:
    """The experiments for a rig expected to be like ``p`` (its pendulum frequency), within ``safety``."""
    v = safety.v_max
    segs: list[Segment] = []
    for sign in (1, -1):
        segs.append(Segment(f"ramp{'+' if sign > 0 else '-'}", 2.5,
                            lambda t, x, xd, s=sign: s * min(v, ramp_rate * t), ramp=True))
    for a in amplitudes:
        a = min(a, v)
        for sign in (1, -1):
            segs.append(Segment(f"step{'+' if sign > 0 else '-'}{a:g}", step_on + step_off,
                                lambda t, x, xd, a=sign * a: a if t < step_on else 0.0))
    rng = random.Random(seed)
    bits = [rng.choice((-1.0, 1.0)) for _ in range(40)]
    prbs_v = min(2.0, v)
    segs.append(Segment("prbs", 2.0, lambda t, x, xd: prbs_v * bits[int(t / 0.05) % 40] - 10.0 * x - 1.0 * xd))
    w = pendulum_frequency(p)
    cycles = 3
    swing_v = min(1.5, v)
    t_ex = cycles * 2 * math.pi / w

    def swing(t: float, x: float, xd: float) -> float:
        """A square wave at the expected frequency (weakly centred), then exactly 0 V: the free decay."""
        return swing_v * (1.0 if math.sin(w * t) >= 0 else -1.0) - 8.0 * x if t < t_ex else 0.0

    segs.append(Segment("swing", t_ex + decay, swing, guarded=False))
    return segs


class Experiments:
    """The programme's state machine: :meth:`update` once per control cycle; ``finished`` at the end.

    ``phase`` is ``settle``, ``recentre``, a segment's name, or ``done``; ``reason`` says why it ended
    (``complete`` or the breach). ``log`` holds (time [s], phase) at every change of phase.
    """

    def __init__(self, segments: list[Segment], safety: Safety, *, rest_angle: float = math.pi) -> None:
        self.segments, self.safety = segments, safety
        self.rest_angle = rest_angle
        self.index = 0
        self.phase = "settle"
        self.reason: str | None = None
        self.t_start: float | None = None
        self.t_phase = 0.0
        self.last_sample_t: float | None = None
        self._hist: deque[tuple[float, float, float]] = deque(maxlen=11)
        self._centred_since: float | None = None
        self._x0 = 0.0
        self._loose_at: float | None = None
        self.log: list[tuple[float, str]] = []
        self.max_abs_x = 0.0
        self.max_abs_v = 0.0
        self.max_swing = 0.0

    @property
    def finished(self) -> bool:
        """True once the programme ended (complete or stopped): it only sends 0 V, disabled, from then."""
        return self.phase == "done"

    def time_left(self, now: float) -> float:
        """A rough figure of the seconds left [s]: the segments still to run, plus one re-centring each."""
        left = sum(s.duration + 1.0 for s in self.segments[self.index:])
        if self.phase in [s.name for s in self.segments]:
            left -= min(now - self.t_phase, self.segments[self.index].duration)
        return max(0.0, left)

    def stop(self, now: float, reason: str) -> None:
        """End the programme at once: 0 V and disabled from the next command on."""
        if not self.finished:
            self.reason = reason
            self._enter(now, "done")

    def _enter(self, now: float, phase: str) -> None:
        self.phase, self.t_phase = phase, now
        self._centred_since = None
        self.log.append((now, phase))

    def _speeds(self) -> tuple[float, float]:
        """(cart speed [m/s], swing speed [rad/s]) over the last 10 samples."""
        if len(self._hist) < 2:
            return 0.0, 0.0
        (t0, x0, p0), (t1, x1, p1) = self._hist[0], self._hist[-1]
        return ((x1 - x0) / (t1 - t0), (p1 - p0) / (t1 - t0)) if t1 > t0 else (0.0, 0.0)

    def update(self, now: float, x: float | None, theta: float | None, *, driver_fault: str | None = None) -> tuple[
            float, bool]:
        """The command (voltage [V], enable) for ``now`` [s], given the newest sample (None: no new sample)."""
        sf = self.safety
        if self.t_start is None:
            self.t_start = now
            self.log.append((now, "settle"))
        if self.finished:
            return 0.0, False
        if x is not None and theta is not None:
            self.last_sample_t = now
            phi = math.remainder(theta - self.rest_angle, 2 * math.pi)
            self._hist.append((now, x, phi))
            self.max_abs_x = max(self.max_abs_x, abs(x))
            swing = abs(phi)
            self.max_swing = max(self.max_swing, swing)
            if abs(x) > sf.x_max:
                self.stop(now, f"cart at {x:+.3f} m, beyond the soft limit +-{sf.x_max:g} m")
            elif swing > sf.swing_max:
                self.stop(now, f"pendulum swing {swing:.2f} rad, beyond {sf.swing_max:g} rad")
        last = self.t_start if self.last_sample_t is None else self.last_sample_t
        if now - last > sf.stale:
            self.stop(now, f"encoder data older than {sf.stale * 1e3:g} ms")
        if driver_fault:
            self.stop(now, f"driver: {driver_fault}")
        if now - self.t_start > sf.t_max:
            self.stop(now, f"time limit {sf.t_max:g} s")
        if self.finished or not self._hist:
            return 0.0, False
        _, xs, phi = self._hist[-1]
        xd, phid = self._speeds()
        if self.phase == "settle":
            if now - self.t_start >= SETTLE_S:
                self._enter(now, "recentre")
            return 0.0, False
        if self.phase == "recentre":
            kp, kd = RECENTRE_GAIN
            quiet = abs(phi) < QUIET_SWING[0] and abs(phid) < QUIET_SWING[1]
            if abs(xs) < RECENTRE_TOL_M and abs(xd) < 0.005 and quiet:
                self._centred_since = self._centred_since if self._centred_since is not None else now
            else:
                self._centred_since = None
            if (self._centred_since is not None and now - self._centred_since > 0.2) or \
                    now - self.t_phase > RECENTRE_TIMEOUT_S:
                if self.index >= len(self.segments):
                    self.reason = "complete"
                    self._enter(now, "done")
                    return 0.0, False
                seg = self.segments[self.index]
                self._x0, self._loose_at = xs, None
                self._enter(now, seg.name)
                return self._clamp(seg.program(0.0, xs, xd)), True
            return self._clamp(-kp * xs - kd * xd - SWING_DAMPING * phi), True
        seg = self.segments[self.index]
        t = now - self.t_phase
        if seg.ramp and self._loose_at is None and abs(xs - self._x0) > 0.002:
            self._loose_at = t
        ended = t >= seg.duration or (seg.ramp and self._loose_at is not None and t - self._loose_at > 0.15)
        if abs(xs) > sf.guard * sf.x_max and seg.guarded:
            ended = True
        if ended:
            self.index += 1
            self._enter(now, "recentre")
            return 0.0, True
        if seg.ramp and self._loose_at is not None:
            return 0.0, True  # broke loose: coast
        return self._clamp(seg.program(t, xs, xd)), True

    def _clamp(self, v: float) -> float:
        v = max(-self.safety.v_max, min(self.safety.v_max, v))
        self.max_abs_v = max(self.max_abs_v, abs(v))
        return v
