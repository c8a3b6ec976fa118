"""The rig's physics: the nonlinear cart-pole with friction, driven by a DC motor through gearbox and belt.

This is the truth the controller cannot see. The equations are the seeds' Newton-Euler form with
cart friction (seed 001, unlinearised):

    (M + m) x_dd + b x_dot + m l theta_dd cos(theta) - m l theta_dot^2 sin(theta) = F
    (J + m l^2) theta_dd - m g l sin(theta) = -m l x_dd cos(theta)

with theta from upright (positive: top leans to +x). The motor puts F = Kg Kt i / r on the cart and
its rotor adds Jm Kg^2 / r^2 to the cart's inertia; the armature obeys L di/dt = V - R i - Ke Kg x_dot / r
(with L = 0 the current follows the voltage at once). End stops at +-track/2 stop the cart dead:
an inelastic impact whose impulse also kicks the pendulum.

The equations are pure functions over frozen parameters; :class:`Plant` integrates them with a fixed-step
classical Runge-Kutta (RK4), ``max_step`` at most per substep.
"""

from __future__ import annotations

import math
from dataclasses import dataclass
from typing import NamedTuple

from hil.params import CartPole, Drive, RigParams

# state: (theta [rad], theta_dot [rad/s], x [m], x_dot [m/s])
State = tuple[float, float, float, float]


class Coefficients(NamedTuple):
    """The constants of the equations of motion, computed once from the parameters.

    a11 = M + M_extra + m [kg]; ml = m l [kg m]; jp = J + m l^2 [kg m^2]; mgl = m g l [N m]; b [N s/m].
    """

    a11: float
    ml: float
    jp: float
    mgl: float
    b: float


def coefficients(cp: CartPole, extra_cart_mass: float = 0.0) -> Coefficients:
    """Coefficients of the cart-pole; ``extra_cart_mass`` [kg] moves with the cart only (reflected rotor)."""
    ml = cp.m * cp.l
    return Coefficients(a11=cp.M + extra_cart_mass + cp.m, ml=ml, jp=cp.J + ml * cp.l, mgl=ml * cp.g, b=cp.b)


def accelerations(c: Coefficients, theta: float, theta_dot: float, x_dot: float, force: float) -> tuple[float, float]:
    """(theta_dd [rad/s^2], x_dd [m/s^2]) of the nonlinear cart-pole under cart force ``force`` [N].

    Solves [[M+m, ml cos], [ml cos, J+ml^2]] [x_dd, theta_dd] = [F - b x_dot + ml theta_dot^2 sin, m g l sin].
    """
    a11, ml, jp, mgl, b = c
    s, co = math.sin(theta), math.cos(theta)
    a12 = ml * co
    r1 = force - b * x_dot + ml * theta_dot * theta_dot * s
    r2 = mgl * s
    det = a11 * jp - a12 * a12
    return (a11 * r2 - a12 * r1) / det, (jp * r1 - a12 * r2) / det


def pinned_theta_acceleration(c: Coefficients, theta: float) -> float:
    """theta_dd [rad/s^2] while the cart is held at an end stop (x_dd = 0)."""
    return c.mgl * math.sin(theta) / c.jp


def motor_force(drive: Drive, current: float) -> float:
    """Force on the cart [N] from armature current [A]: Kg Kt i / r."""
    return drive.gear_ratio * drive.Kt * current / drive.pulley_radius


def back_emf(drive: Drive, x_dot: float) -> float:
    """Back-EMF [V] at cart speed x_dot [m/s]: Ke * (motor speed Kg x_dot / r)."""
    return drive.Ke * drive.gear_ratio * x_dot / drive.pulley_radius


def quasi_static_current(drive: Drive, voltage: float, x_dot: float) -> float:
    """Armature current [A] with the inductance neglected: (V - back-EMF) / R."""
    return (voltage - back_emf(drive, x_dot)) / drive.R


@dataclass
class PlantState:
    """The plant's mutable state: mechanics, armature current [A], end-stop contact (-1, 0, +1), time [s]."""

    theta: float
    theta_dot: float
    x: float
    x_dot: float
    current: float = 0.0
    at_stop: int = 0
    t: float = 0.0
    impacts: int = 0

    @property
    def mech(self) -> State:
        """(theta, theta_dot, x, x_dot)."""
        return (self.theta, self.theta_dot, self.x, self.x_dot)


class Plant:
    """The integrated rig physics. ``advance(dt, voltage, disturbance)`` moves time on by ``dt`` [s]."""

    def __init__(self, p: RigParams, *, theta0: float = 0.0, x0: float = 0.0, max_step: float = 2.5e-4) -> None:
        self.cp = p.cartpole
        self.drive = p.drive
        self.x_stop = p.track.length / 2.0
        if abs(x0) >= self.x_stop:
            raise ValueError(f"x0 = {x0} m is beyond the end stops (+-{self.x_stop} m)")
        self.max_step = max_step
        self.coef = coefficients(self.cp, self.drive.reflected_mass)
        self.s = PlantState(theta=theta0, theta_dot=0.0, x=x0, x_dot=0.0)

    # -- the dynamics -------------------------------------------------------------------------------
    def _acc(self, theta: float, theta_dot: float, x_dot: float, force: float) -> tuple[float, float]:
        """(theta_dd, x_dd), honouring an end stop the cart is pressed against."""
        theta_dd, x_dd = accelerations(self.coef, theta, theta_dot, x_dot, force)
        if self.s.at_stop and x_dd * self.s.at_stop > 0:  # still pushing into the stop: the cart stays put
            return pinned_theta_acceleration(self.coef, theta), 0.0
        return theta_dd, x_dd

    def _substep(self, h: float, voltage: float, disturbance: float) -> None:
        """One RK4 step of length h [s]; the force is f0 - kd * x_dot over the step."""
        s = self.s
        d = self.drive
        if d.L > 0:
            # exact exponential response of the armature over h, back-EMF frozen at the start
            i_ss = quasi_static_current(d, voltage, s.x_dot)
            tau = d.L / d.R
            decay = math.exp(-h / tau)
            i_mean = i_ss + (s.current - i_ss) * tau / h * (1.0 - decay)
            s.current = i_ss + (s.current - i_ss) * decay
            f0, kd = motor_force(d, i_mean) + disturbance, 0.0
        else:
            f0 = motor_force(d, voltage / d.R) + disturbance
            kd = motor_force(d, back_emf(d, 1.0) / d.R)  # N per (m/s)
        th, w, x, v = s.theta, s.theta_dot, s.x, s.x_dot
        a1, b1 = self._acc(th, w, v, f0 - kd * v)
        th2, w2, v2 = th + 0.5 * h * w, w + 0.5 * h * a1, v + 0.5 * h * b1
        a2, b2 = self._acc(th2, w2, v2, f0 - kd * v2)
        th3, w3, v3 = th + 0.5 * h * w2, w + 0.5 * h * a2, v + 0.5 * h * b2
        a3, b3 = self._acc(th3, w3, v3, f0 - kd * v3)
        th4, w4, v4 = th + h * w3, w + h * a3, v + h * b3
        a4, b4 = self._acc(th4, w4, v4, f0 - kd * v4)
        k = h / 6.0
        s.theta = th + k * (w + 2.0 * w2 + 2.0 * w3 + w4)
        s.theta_dot = w + k * (a1 + 2.0 * a2 + 2.0 * a3 + a4)
        s.x = x + k * (v + 2.0 * v2 + 2.0 * v3 + v4)
        s.x_dot = v + k * (b1 + 2.0 * b2 + 2.0 * b3 + b4)
        if d.L == 0:
            s.current = quasi_static_current(d, voltage, s.x_dot)
        s.t += h
        self._end_stops()

    def _end_stops(self) -> None:
        s = self.s
        for side in (-1, 1):
            if s.x * side >= self.x_stop:
                if s.x_dot * side > 0:  # an impact: the cart stops dead, the pendulum keeps its momentum
                    s.theta_dot += self.coef.ml * math.cos(s.theta) * s.x_dot / self.coef.jp
                    s.impacts += 1
                s.x, s.x_dot, s.at_stop = side * self.x_stop, 0.0, side
                return
        if s.at_stop and abs(s.x) < self.x_stop:
            s.at_stop = 0

    def advance(self, dt: float, voltage: float, disturbance: float = 0.0) -> None:
        """Integrate ``dt`` [s] with the motor at ``voltage`` [V] and a cart force ``disturbance`` [N]."""
        if dt <= 0:
            return
        n = max(1, math.ceil(dt / self.max_step - 1e-9))
        h = dt / n
        for _ in range(n):
            self._substep(h, voltage, disturbance)
