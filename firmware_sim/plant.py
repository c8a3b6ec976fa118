"""The rig's physics: the nonlinear cart-pole with friction, driven by a DC motor through gearbox and belt.

This is the truth the controller cannot see. The equations are the seeds' Newton-Euler form with
cart friction (seed 001, unlinearised):

    (M + m) x_dd + b x_dot + m l theta_dd cos(theta) - m l theta_dot^2 sin(theta) = F
    (J + m l^2) theta_dd - m g l sin(theta) = -m l x_dd cos(theta)

with theta from upright (positive: top leans to +x). The motor puts F = Kg Kt i / r on the cart and
its rotor adds Jm Kg^2 / r^2 to the cart's inertia; the armature obeys L di/dt = V - R i - Ke Kg x_dot / r
(with L = 0 the current follows the voltage at once). End stops at +-track/2 stop the cart dead:
an inelastic impact whose impulse also kicks the pendulum.

Pure functions over frozen parameters; the integrator (RK4, fixed step) is separate from the equations.
"""

from __future__ import annotations

import math
from dataclasses import dataclass

from hil.params import CartPole, Drive, RigParams

# state: (theta [rad], theta_dot [rad/s], x [m], x_dot [m/s])
State = tuple[float, float, float, float]


def accelerations(cp: CartPole, state: State, force: float, extra_cart_mass: float = 0.0) -> tuple[float, float]:
    """(theta_dd [rad/s^2], x_dd [m/s^2]) of the nonlinear cart-pole under cart force ``force`` [N].

    ``extra_cart_mass`` [kg] is inertia that moves with the cart only (the motor's reflected rotor).
    """
    theta, theta_dot, _x, x_dot = state
    s, c = math.sin(theta), math.cos(theta)
    ml = cp.m * cp.l
    # [[M+m, ml c], [ml c, J+ml^2]] [x_dd, theta_dd] = [F - b x_dot + ml theta_dot^2 s, m g l s]
    a11 = cp.M + extra_cart_mass + cp.m
    a12 = ml * c
    a22 = cp.J + ml * cp.l
    r1 = force - cp.b * x_dot + ml * theta_dot * theta_dot * s
    r2 = ml * cp.g * s
    det = a11 * a22 - a12 * a12
    x_dd = (a22 * r1 - a12 * r2) / det
    theta_dd = (a11 * r2 - a12 * r1) / det
    return theta_dd, x_dd


def pinned_theta_acceleration(cp: CartPole, state: State) -> float:
    """theta_dd [rad/s^2] while the cart is held at an end stop (x_dd = 0)."""
    return cp.m * cp.g * cp.l * math.sin(state[0]) / (cp.J + cp.m * cp.l**2)


def motor_force(drive: Drive, current: float) -> float:
    """Force on the cart [N] from armature current [A]: Kg Kt i / r."""
    return drive.gear_ratio * drive.Kt * current / drive.pulley_radius


def back_emf(drive: Drive, x_dot: float) -> float:
    """Back-EMF [V] at cart speed x_dot [m/s]: Ke * (motor speed Kg x_dot / r)."""
    return drive.Ke * drive.gear_ratio * x_dot / drive.pulley_radius


def quasi_static_current(drive: Drive, voltage: float, x_dot: float) -> float:
    """Armature current [A] with the inductance neglected: (V - back-EMF) / R."""
    return (voltage - back_emf(drive, x_dot)) / drive.R


def rk4(f, y: tuple[float, ...], h: float) -> tuple[float, ...]:
    """One classical Runge-Kutta step of y' = f(y) with step h."""
    k1 = f(y)
    k2 = f(tuple(a + 0.5 * h * b for a, b in zip(y, k1)))
    k3 = f(tuple(a + 0.5 * h * b for a, b in zip(y, k2)))
    k4 = f(tuple(a + h * b for a, b in zip(y, k3)))
    return tuple(a + h / 6.0 * (b1 + 2 * b2 + 2 * b3 + b4) for a, b1, b2, b3, b4 in zip(y, k1, k2, k3, k4))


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
        self.extra_mass = self.drive.reflected_mass
        self.s = PlantState(theta=theta0, theta_dot=0.0, x=x0, x_dot=0.0)

    # -- the dynamics -------------------------------------------------------------------------------
    def _mech_derivative(self, y: State, current: float, disturbance: float) -> State:
        force = motor_force(self.drive, current) + disturbance
        if self.s.at_stop:
            theta_dd, x_dd = accelerations(self.cp, y, force, self.extra_mass)
            if x_dd * self.s.at_stop > 0:  # still pushing into the stop: the cart stays put
                return (y[1], pinned_theta_acceleration(self.cp, y), 0.0, 0.0)
            return (y[1], theta_dd, y[3], x_dd)
        theta_dd, x_dd = accelerations(self.cp, y, force, self.extra_mass)
        return (y[1], theta_dd, y[3], x_dd)

    def _substep(self, h: float, voltage: float, disturbance: float) -> None:
        s = self.s
        if self.drive.L > 0:
            # exact exponential response of the armature over h, back-EMF frozen at the start
            i_ss = quasi_static_current(self.drive, voltage, s.x_dot)
            tau = self.drive.L / self.drive.R
            decay = math.exp(-h / tau)
            i_mean = i_ss + (s.current - i_ss) * tau / h * (1.0 - decay)
            s.current = i_ss + (s.current - i_ss) * decay
            y = rk4(lambda y: self._mech_derivative(y, i_mean, disturbance), s.mech, h)
        else:

            def f(y: State) -> State:
                return self._mech_derivative(y, quasi_static_current(self.drive, voltage, y[3]), disturbance)

            y = rk4(f, s.mech, h)
            s.current = quasi_static_current(self.drive, voltage, y[3])
        s.theta, s.theta_dot, s.x, s.x_dot = y
        s.t += h
        self._end_stops()

    def _end_stops(self) -> None:
        s = self.s
        for side in (-1, 1):
            if s.x * side >= self.x_stop:
                if s.x_dot * side > 0:  # an impact: the cart stops dead, the pendulum keeps its momentum
                    jp = self.cp.J + self.cp.m * self.cp.l**2
                    s.theta_dot += self.cp.m * self.cp.l * math.cos(s.theta) * s.x_dot / jp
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
