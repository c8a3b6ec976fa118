"""Linearised cart-pole models about upright, derived from the seeds' formulas.

State order (seed 001): ``[theta, theta_dot, x, x_dot]``; outputs ``[theta, x]``.
theta is measured from upright, positive when the pendulum's top leans towards +x.

The linearised equations of motion (seed 001, sin(theta) ~ theta, cos(theta) ~ 1, theta_dot^2 ~ 0):

    (J + m l^2) theta_dd + m l x_dd = m g l theta
    m l theta_dd + (M + m) x_dd     = F - b x_dot

are a 2x2 linear system in (theta_dd, x_dd) with mass matrix [[J + m l^2, m l], [m l, M + m]]
whose determinant is J (M + m) + M m l^2. Solving it gives A and B; nothing here is a printed number.
"""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np

from hil.params import CartPole, Drive, RigParams

STATE_NAMES = ("theta", "theta_dot", "x", "x_dot")
STATE_UNITS = ("rad", "rad/s", "m", "m/s")
OUTPUT_NAMES = ("theta", "x")
INPUT_UNITS = {"force": "N", "acceleration": "m/s^2", "voltage": "V"}
C_MEAS = np.array([[1.0, 0.0, 0.0, 0.0], [0.0, 0.0, 1.0, 0.0]])


@dataclass(frozen=True)
class LinearModel:
    """A continuous state-space model x' = A x + B u, y = C x + D u, with its input kind."""

    A: np.ndarray
    B: np.ndarray
    C: np.ndarray
    D: np.ndarray
    input: str

    @property
    def input_unit(self) -> str:
        """Unit of the input u."""
        return INPUT_UNITS[self.input]


def mass_matrix(cp: CartPole) -> np.ndarray:
    """The linearised mass matrix acting on (theta_dd, x_dd) [kg m^2, kg m; kg m, kg]."""
    return np.array([[cp.J + cp.m * cp.l**2, cp.m * cp.l], [cp.m * cp.l, cp.M + cp.m]])


def denominator(cp: CartPole) -> float:
    """det(mass matrix) = J (M + m) + M m l^2, the seeds' common denominator [kg^2 m^2]."""
    return cp.J * (cp.M + cp.m) + cp.M * cp.m * cp.l**2


def force_model(cp: CartPole) -> LinearModel:
    """Linear model with the horizontal force on the cart F [N] as input (seeds 000 and 001)."""
    Minv = np.linalg.inv(mass_matrix(cp))
    # generalized forces, linear in (theta, x_dot, F): [m g l theta, F - b x_dot]
    dq_theta = np.array([cp.m * cp.g * cp.l, 0.0])
    dq_xdot = np.array([0.0, -cp.b])
    dq_force = np.array([0.0, 1.0])
    acc_theta, acc_xdot, acc_force = Minv @ dq_theta, Minv @ dq_xdot, Minv @ dq_force
    A = np.zeros((4, 4))
    A[0, 1] = 1.0
    A[2, 3] = 1.0
    A[1, 0], A[3, 0] = acc_theta
    A[1, 3], A[3, 3] = acc_xdot
    B = np.array([[0.0], [acc_force[0]], [0.0], [acc_force[1]]])
    return LinearModel(A=A, B=B, C=C_MEAS.copy(), D=np.zeros((2, 1)), input="force")


def acceleration_model(cp: CartPole) -> LinearModel:
    """Linear model with the cart acceleration a [m/s^2] as input (seed 000, second variant).

    Only the pendulum's equation is used: (J + m l^2) theta_dd - m g l theta = -m l a. For a uniform
    rod (J = m l^2 / 3) this is theta_dd = 3g/(4l) theta - 3/(4l) a.
    """
    jp = cp.J + cp.m * cp.l**2
    A = np.zeros((4, 4))
    A[0, 1] = 1.0
    A[2, 3] = 1.0
    A[1, 0] = cp.m * cp.g * cp.l / jp
    B = np.array([[0.0], [-cp.m * cp.l / jp], [0.0], [1.0]])
    return LinearModel(A=A, B=B, C=C_MEAS.copy(), D=np.zeros((2, 1)), input="acceleration")


def drive_equivalent(cp: CartPole, drive: Drive) -> CartPole:
    """The cart-pole as the voltage sees it: rotor inertia added to M, back-EMF damping added to b.

    With the inductance neglected (L/R is far below a control period) the drive puts
    F = (Kg Kt / (R r)) V - (Kg^2 Kt Ke / (R r^2)) x_dot - (Jm Kg^2 / r^2) x_dd on the cart.
    """
    return CartPole(
        M=cp.M + drive.reflected_mass, m=cp.m, l=cp.l, J=cp.J, b=cp.b + drive.back_emf_damping, g=cp.g
    )


def voltage_model(cp: CartPole, drive: Drive) -> LinearModel:
    """Linear model with the motor voltage V [V] as input, through the DC motor, gearbox and belt."""
    fm = force_model(drive_equivalent(cp, drive))
    return LinearModel(A=fm.A, B=fm.B * drive.force_per_volt, C=fm.C, D=fm.D, input="voltage")


def linear_model(p: RigParams, kind: str | None = None) -> LinearModel:
    """The linear model of rig ``p`` for input ``kind`` (force, acceleration, voltage)."""
    kind = kind or p.control.input
    if kind == "force":
        return force_model(p.cartpole)
    if kind == "acceleration":
        return acceleration_model(p.cartpole)
    if kind == "voltage":
        return voltage_model(p.cartpole, p.drive)
    raise ValueError(f"unknown input kind {kind!r}")


def _trimmed(tf: object, tol: float = 1e-9) -> object:
    """``tf`` with numerically-zero polynomial coefficients set to exactly zero, then minimal."""
    import control

    num = np.atleast_1d(np.squeeze(tf.num[0][0])).astype(float)
    den = np.atleast_1d(np.squeeze(tf.den[0][0])).astype(float)
    scale = max(np.max(np.abs(num)), np.max(np.abs(den)))
    num[np.abs(num) < tol * scale] = 0.0
    den[np.abs(den) < tol * scale] = 0.0
    num = np.trim_zeros(num, "f") if np.any(num) else np.array([0.0])
    return control.minreal(control.tf(num, np.trim_zeros(den, "f")), verbose=False)


def transfer_functions(model: LinearModel) -> dict[str, object]:
    """Transfer functions theta/u, x/u and x/theta (python-control ``TransferFunction``), minimal."""
    import control

    tf = control.ss2tf(control.ss(model.A, model.B, model.C, model.D))
    theta_u = _trimmed(tf[0, 0])
    x_u = _trimmed(tf[1, 0])
    x_theta = _trimmed(x_u / theta_u)
    return {"theta/u": theta_u, "x/u": x_u, "x/theta": x_theta}


def tf_coefficients(tf: object) -> dict[str, list[float]]:
    """Numerator and denominator coefficients (highest power first) of a SISO transfer function."""
    return {
        "num": [float(c) for c in np.atleast_1d(np.squeeze(tf.num[0][0]))],
        "den": [float(c) for c in np.atleast_1d(np.squeeze(tf.den[0][0]))],
    }
