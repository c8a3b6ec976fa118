"""Swing-up from hanging by energy control (Åström & Furuta 2000), pure functions and one small observer.

Angles from upright, positive when the top leans towards +x (as everywhere in :mod:`hil.control`). The
pendulum's own equation with the cart's acceleration a as input (seed 000's second model, unlinearised):

    J_p theta_dd = m g l sin(theta) - m l cos(theta) a,      J_p = J + m l^2 (inertia about the pivot)

Its energy, zero upright at rest and -2 m g l hanging at rest,

    E = 1/2 J_p theta_dot^2 + m g l (cos(theta) - 1),

changes only through the cart: dE/dt = -m l a theta_dot cos(theta). The law

    a = a_max sat(k (E - E0) / (2 m g l) sign(theta_dot cos theta))  -  (k_x x + k_v x_dot)

pumps energy in (E < E0) or out (E > E0) at up to a_max per unit of |theta_dot cos theta|, while a
centring term holds the cart near the middle. A track guard overrides both when the cart, braking at
a_max, would not stop before the swing's travel limit. The wanted acceleration becomes a voltage through
the cart's own equation (rotor inertia, back-EMF, viscous and Coulomb friction fed forward, and the
pendulum's reaction on the cart).
"""

from __future__ import annotations

import math
from dataclasses import dataclass, replace

from hil.params import CartPole, Drive, RigParams, swing_a_max


def pivot_inertia(cp: CartPole) -> float:
    """J_p = J + m l^2 [kg m^2]: the pendulum's inertia about its pivot."""
    return cp.J + cp.m * cp.l**2


def energy(cp: CartPole, theta: float, theta_dot: float) -> float:
    """The pendulum's energy [J] relative to upright at rest: 1/2 J_p theta_dot^2 + m g l (cos theta - 1)."""
    return 0.5 * pivot_inertia(cp) * theta_dot**2 + cp.m * cp.g * cp.l * (math.cos(theta) - 1.0)


def energy_fraction(cp: CartPole, theta: float, theta_dot: float) -> float:
    """E above upright as a fraction of 2 m g l (0 upright at rest, -1 hanging at rest)."""
    return energy(cp, theta, theta_dot) / (2.0 * cp.m * cp.g * cp.l)


def energy_rate(cp: CartPole, theta: float, theta_dot: float, a: float) -> float:
    """dE/dt [W] when the cart accelerates at a [m/s^2]: -m l a theta_dot cos theta."""
    return -cp.m * cp.l * a * theta_dot * math.cos(theta)


def hanging_energy(cp: CartPole) -> float:
    """E of the pendulum hanging at rest [J]: -2 m g l."""
    return -2.0 * cp.m * cp.g * cp.l


@dataclass(frozen=True)
class SwingTuning:
    """The law's tuning: a_max [m/s^2] the largest acceleration asked for; k [-] the energy gain on
    (E - E0) / (2 m g l) (large: bang-bang until close to E0); k_x [1/s^2], k_v [1/s] the cart centring;
    x_guard [m] the travel the guard keeps the cart inside; e0_margin [-] the target E0 as a fraction of
    2 m g l above upright (a little extra carries the pendulum through friction to the catch). No defaults
    here: they live once, in :class:`hil.params.SwingUpTuning` (:meth:`SwingUp.from_params`). lead [s]: how
    long the cart runs on before a command acts (the sample's age, the observer's lag, the hold until the
    next command: :data:`LEAD_PERIODS` loop periods, set by :meth:`SwingUp.at_period`; 0 an ideal loop)."""

    a_max: float
    k: float
    k_x: float
    k_v: float
    x_guard: float
    e0_margin: float
    lead: float = 0.0


def natural_frequency(cp: CartPole) -> float:
    """omega = sqrt(m g l / J_p) [rad/s]: the hanging pendulum's small swings."""
    return math.sqrt(cp.m * cp.g * cp.l / pivot_inertia(cp))


def track_a_max(cp: CartPole, x_guard: float) -> float:
    """The largest pumping acceleration [m/s^2] the track holds: omega^2 x_guard. Pumping at the pendulum's
    own frequency, an acceleration of amplitude a moves the cart a / omega^2 either side, which must fit
    inside the guard: more only runs the cart into the guard, whose braking takes the energy out again (a
    long pendulum's slow swing on a short track)."""
    return natural_frequency(cp) ** 2 * x_guard


def wanted_acceleration(cp: CartPole, tune: SwingTuning, theta: float, theta_dot: float, x: float,
                        x_dot: float) -> float:
    """The cart acceleration [m/s^2] the energy law and the centring ask for, with the track guard."""
    depth = 2.0 * cp.m * cp.g * cp.l
    e0 = tune.e0_margin * depth
    e = energy(cp, theta, theta_dot)
    s = theta_dot * math.cos(theta)
    # at rest (s = 0: a still pendulum on a quantised encoder reads no motion at all) the law alone would
    # never start: the pendulum gets its first push from one side
    direction = -1.0 if s < 0 else 1.0
    pump = tune.a_max * max(-1.0, min(1.0, tune.k * (e - e0) / depth)) * direction
    a = pump - (tune.k_x * x + tune.k_v * x_dot)
    a = max(-tune.a_max, min(tune.a_max, a))
    # the guard: moving outwards, the distance the cart runs on for ``lead`` and then braking at a_max must
    # fit inside x_guard
    if x_dot != 0.0:
        outward = math.copysign(1.0, x_dot)
        stop_at = x + x_dot * tune.lead + outward * x_dot**2 / (2.0 * tune.a_max)
        if outward * stop_at >= tune.x_guard:
            a = -outward * tune.a_max
    return a


def voltage_for(cp: CartPole, drive: Drive, a: float, theta: float, theta_dot: float, x_dot: float) -> float:
    """The motor voltage [V] that gives the cart the acceleration a [m/s^2] in the state (theta, theta_dot,
    x_dot), from the nonlinear cart equation

        (M + M_r + m) a + m l cos(theta) theta_dd - m l sin(theta) theta_dot^2 = F - b x_dot - F_c sign(x_dot)

    with theta_dd from the pendulum's equation and F = (Kg Kt / (R r)) V - (Kg^2 Kt Ke / (R r^2)) x_dot
    (rotor inertia M_r = Jm Kg^2 / r^2 on the left). Coulomb friction is fed forward only when moving."""
    jp = pivot_inertia(cp)
    s, c = math.sin(theta), math.cos(theta)
    theta_dd = (cp.m * cp.g * cp.l * s - cp.m * cp.l * c * a) / jp
    friction = cp.b * x_dot + (math.copysign(cp.coulomb, x_dot) if x_dot != 0.0 else 0.0)
    force = ((cp.M + drive.reflected_mass + cp.m) * a + cp.m * cp.l * c * theta_dd
             - cp.m * cp.l * s * theta_dot**2 + friction)
    return (force + drive.back_emf_damping * x_dot) / drive.force_per_volt


@dataclass
class SwingObserver:
    """Angle and position with their rates, over the full circle, from quantised samples.

    A steady-state Kalman filter of a constant-velocity model per axis (an alpha-beta filter) at the
    sample period; the angle's innovation is taken modulo 2 pi, so ``theta`` runs on across +-pi and
    counts whole turns (a pendulum that falls over and keeps spinning is tracked without a jump).
    ``bandwidth`` [rad/s] sets the gains (alpha = 1 - exp(-2 w dt) style: a critically damped pair of
    poles at exp(-w dt)). Reset from a sample before the first use.
    """

    dt: float
    bandwidth: float = 60.0
    theta: float = 0.0
    theta_dot: float = 0.0
    x: float = 0.0
    x_dot: float = 0.0
    initialised: bool = False

    def __post_init__(self) -> None:
        z = math.exp(-self.bandwidth * self.dt)  # both closed-loop poles of the alpha-beta filter here
        self.alpha = 1.0 - z * z
        self.beta = (1.0 - z) ** 2

    def reset(self, theta: float, x: float) -> None:
        """Start at rest at the sample (theta [rad], x [m]); the angle is taken in [0, 2 pi) so that turns
        count from hanging (pi) whichever side of the wrap the first sample fell on."""
        self.theta, self.x, self.theta_dot, self.x_dot = theta % (2.0 * math.pi), x, 0.0, 0.0
        self.initialised = True

    def update(self, theta: float, x: float, steps: int = 1) -> None:
        """Take a sample ``steps`` periods after the last (a lost sample is a longer step)."""
        if not self.initialised:
            self.reset(theta, x)
            return
        h = self.dt * max(1, steps)
        th_pred = self.theta + self.theta_dot * h
        x_pred = self.x + self.x_dot * h
        r_th = math.remainder(theta - th_pred, 2.0 * math.pi)
        r_x = x - x_pred
        self.theta = th_pred + self.alpha * r_th
        self.theta_dot += self.beta / h * r_th
        self.x = x_pred + self.alpha * r_x
        self.x_dot += self.beta / h * r_x

    @property
    def turns(self) -> int:
        """Whole turns the angle has made from hanging (signed; 0 until a first full turn)."""
        return int((self.theta - math.pi) / (2.0 * math.pi))

    @property
    def theta_upright(self) -> float:
        """The angle [rad] from the nearest upright, in [-pi, pi)."""
        return math.remainder(self.theta, 2.0 * math.pi)


# the track guard keeps the cart inside this share of limits.swing_x_max: braking at a_max overshoots
# the guard by what one control period and the drive's lag add, which must stay inside the limit
GUARD_SHARE = 0.8
# a command acts on the cart about two loop periods after the state it answers was sampled: the sample's age
# (up to a period), the observer's lag (its rate is nearly a difference of the last two samples at a slow
# loop: half a period) and the zero-order hold (half a period)
LEAD_PERIODS = 2.0
# a pass over the top that was not caught halves the target's margin above upright (while no smaller margin
# has fallen short): the next pass comes slower (the rate at upright goes with the square root of the margin)
MISS_FACTOR = 0.5


@dataclass
class TargetSearch:
    """The target's margin above upright [fraction of 2 m g l], searched between the pendulum's visits to
    the upper half: a pass over the top that was not caught was too fast (too much margin), a turn back
    short of upright after such a pass too slow. Between the two it bisects; before any pass it keeps
    the configured margin (turning back while the energy is still being pumped up is no miss)."""

    margin: float
    too_fast: float | None = None  # the last margin that passed over the top uncaught
    too_slow: float | None = None  # the last margin that turned back short of upright after a pass

    def passed_over(self) -> float:
        """A pass over the top, not caught: the new margin."""
        self.too_fast = self.margin
        self.margin = 0.5 * (self.too_slow + self.margin) if self.too_slow is not None else MISS_FACTOR * self.margin
        return self.margin

    def turned_short(self) -> float:
        """A turn back short of upright: the new margin (unchanged before any pass over the top)."""
        if self.too_fast is not None:
            self.too_slow = self.margin
            self.margin = 0.5 * (self.margin + self.too_fast)
        return self.margin


@dataclass(frozen=True)
class SwingUp:
    """Everything the controller needs to swing up: the model it pumps with, the law's tuning and the limits.

    voltage [V]: the largest command while swinging; time [s]: the longest swing (from the first
    swing-up start); x_max [m]: the cart's travel while swinging (a breach is a fault; the guard keeps
    inside GUARD_SHARE of it); energy [-]: the largest E above upright as a fraction of 2 m g l;
    attempts: catches tried before a safe stop; catch_rate [rad/s]: the hand-over's rate bound when the
    design has no catch region; catch_x_share [-]: the share of limits.x_max the catch's predicted cart
    excursion must stay inside; bandwidth [rad/s]: the observer's.
    """

    cartpole: CartPole
    drive: Drive
    tuning: SwingTuning
    voltage: float
    time: float
    x_max: float
    energy: float
    attempts: int = 3
    catch_rate: float = 3.0
    catch_x_share: float = 0.9
    bandwidth: float = 60.0

    @classmethod
    def from_params(cls, p: RigParams) -> SwingUp:
        """The swing-up of the design's parameters: ``limits.swing_*`` and the ``swingup`` section."""
        su, lim = p.swingup, p.limits
        x_max = min(lim.swing_x_max, lim.x_max)
        a_max = swing_a_max(p) if su.a_max > 0 else min(swing_a_max(p), track_a_max(p.cartpole, GUARD_SHARE * x_max))
        tune = SwingTuning(a_max=a_max, k=su.k, k_x=su.k_x, k_v=su.k_v,
                           x_guard=GUARD_SHARE * x_max, e0_margin=su.e0_margin)
        return cls(cartpole=p.cartpole, drive=p.drive, tuning=tune, voltage=min(lim.swing_voltage, p.driver.v_limit),
                   time=lim.swing_time, x_max=x_max, energy=lim.swing_energy, attempts=su.attempts,
                   catch_rate=su.catch_rate, catch_x_share=su.catch_x_share)

    def at_period(self, dt: float) -> SwingUp:
        """This swing-up for a loop of period dt [s]: the guard's lead :data:`LEAD_PERIODS` x dt."""
        return replace(self, tuning=replace(self.tuning, lead=LEAD_PERIODS * dt))

    def with_margin(self, e0_margin: float) -> SwingUp:
        """This swing-up with another target margin above upright [fraction of 2 m g l]."""
        return replace(self, tuning=replace(self.tuning, e0_margin=e0_margin))

    def command(self, theta: float, theta_dot: float, x: float, x_dot: float) -> float:
        """The voltage [V] of the energy law in the state (theta absolute [rad], rates), clamped to ``voltage``."""
        a = wanted_acceleration(self.cartpole, self.tuning, theta, theta_dot, x, x_dot)
        v = voltage_for(self.cartpole, self.drive, a, theta, theta_dot, x_dot)
        return max(-self.voltage, min(self.voltage, v)) if math.isfinite(v) else 0.0

    def energy_fraction(self, theta: float, theta_dot: float) -> float:
        """E above upright as a fraction of 2 m g l (0 upright at rest, -1 hanging at rest)."""
        return energy_fraction(self.cartpole, theta, theta_dot)
