"""The linear models reproduce the seeds' derivations; the rig's nonlinear dynamics agree with them.

Two independent derivations must agree: the design's A, B (from the seeds' linearised formulas) and a
finite-difference Jacobian of the rig's nonlinear equations; and the rig's Newton-Euler equations and
a Lagrangian derivation done here with sympy.
"""

from __future__ import annotations

import math

import numpy as np
import pytest
import sympy as sp

from firmware_sim.plant import accelerations, back_emf, coefficients, motor_force
from hil import params
from hil.control import model

# numbers printed in seed 001 (frictionless force-input model, M=1.42, m=0.12, l=0.188, J=0.0014, g=9.8)
SEED001_A21, SEED001_A41 = 41.6300, -0.6099
SEED001_B2, SEED001_B4 = -2.7584, 0.6898


def frictionless(name: str) -> params.RigParams:
    return params.override(params.load(name), ["cartpole.b=0"])


def test_seed_001_force_model_matches_the_printed_matrices():
    m = model.force_model(frictionless("seed-001").cartpole)
    assert m.A[1, 0] == pytest.approx(SEED001_A21, abs=0.01)
    assert m.A[3, 0] == pytest.approx(SEED001_A41, abs=1e-4)
    assert m.B[1, 0] == pytest.approx(SEED001_B2, abs=1e-4)
    assert m.B[3, 0] == pytest.approx(SEED001_B4, abs=1e-4)
    np.testing.assert_array_equal(m.A[[0, 2]], [[0, 1, 0, 0], [0, 0, 0, 1]])
    np.testing.assert_array_equal(m.C, [[1, 0, 0, 0], [0, 0, 1, 0]])


def test_force_model_equals_the_seeds_closed_form_with_friction():
    cp = params.load("seed-001").cartpole
    M, m_, L, J, b, g = cp.M, cp.m, cp.l, cp.J, cp.b, cp.g
    q = J * (M + m_) + M * m_ * L**2
    fm = model.force_model(cp)
    expected_A = np.array([
        [0, 1, 0, 0],
        [(M + m_) * m_ * g * L / q, 0, 0, m_ * L * b / q],
        [0, 0, 0, 1],
        [-(m_**2) * g * L**2 / q, 0, 0, -(J + m_ * L**2) * b / q],
    ])
    np.testing.assert_allclose(fm.A, expected_A, rtol=1e-12, atol=1e-12)
    np.testing.assert_allclose(fm.B.ravel(), [0, -m_ * L / q, 0, (J + m_ * L**2) / q], rtol=1e-12)
    assert model.denominator(cp) == pytest.approx(q)


def test_seed_000_numbers_follow_from_its_formula_not_all_as_printed():
    fm = model.force_model(params.load("seed-000").cartpole)
    # x_dd = 0.44 F - 3.33 theta as printed ...
    assert fm.B[3, 0] == pytest.approx(0.4444, abs=1e-4)
    assert fm.A[3, 0] == pytest.approx(-3.3333, abs=1e-4)
    # ... but theta_dd = (M+m) m g l / q theta - m l / q F gives 20 and -0.667, where the note prints 12 and -0.4
    assert fm.A[1, 0] == pytest.approx(20.0)
    assert fm.B[1, 0] == pytest.approx(-2.0 / 3.0)
    tfs = model.transfer_functions(fm)
    theta_f = model.tf_coefficients(tfs["theta/u"])
    assert theta_f["num"] == pytest.approx([-2.0 / 3.0])
    assert theta_f["den"] == pytest.approx([1.0, 0.0, -20.0], abs=1e-9)
    x_theta = model.tf_coefficients(tfs["x/theta"])  # the note: (-1.1 s^2 + 10) / s^2
    assert x_theta["num"] == pytest.approx([-2.0 / 3.0, 0.0, 10.0], abs=1e-9)
    assert x_theta["den"] == pytest.approx([1.0, 0.0, 0.0], abs=1e-9)


def test_seed_001_theta_over_x_has_a_negative_gain():
    tfs = model.transfer_functions(model.force_model(frictionless("seed-001").cartpole))
    x_theta = model.tf_coefficients(tfs["x/theta"])
    # theta/x = s^2 / (num) with num = -0.25006 s^2 + 9.8  ->  theta/x = -3.9991 s^2 / (s^2 - 39.19)
    gain = 1.0 / x_theta["num"][0]
    pole = -x_theta["num"][2] / x_theta["num"][0]
    assert gain == pytest.approx(-3.9991, abs=1e-3)  # the note prints +3.9988
    assert pole == pytest.approx(39.1911, abs=1e-3)


def test_acceleration_model_for_a_uniform_rod_is_3g_over_4l():
    cp = params.load("seed-000").cartpole
    am = model.acceleration_model(cp)
    assert am.A[1, 0] == pytest.approx(3 * cp.g / (4 * cp.l))
    assert am.B[1, 0] == pytest.approx(-3 / (4 * cp.l))
    assert am.B[3, 0] == 1.0


def test_voltage_model_is_the_force_model_through_the_drive():
    p = params.load("default")
    vm = model.voltage_model(p.cartpole, p.drive)
    eq = model.drive_equivalent(p.cartpole, p.drive)
    assert pytest.approx(p.cartpole.M + p.drive.reflected_mass) == eq.M
    assert eq.b == pytest.approx(p.cartpole.b + p.drive.back_emf_damping)
    np.testing.assert_allclose(vm.B, model.force_model(eq).B * p.drive.force_per_volt)


def _rig_derivative(p: params.RigParams, state: np.ndarray, voltage: float) -> np.ndarray:
    """The rig's nonlinear state derivative with the inductance neglected (quasi-static current)."""
    c = coefficients(p.cartpole, p.drive.reflected_mass)
    theta, theta_dot, _x, x_dot = state
    current = (voltage - back_emf(p.drive, x_dot)) / p.drive.R
    thdd, xdd = accelerations(c, theta, theta_dot, x_dot, motor_force(p.drive, current))
    return np.array([theta_dot, thdd, x_dot, xdd])


@pytest.mark.parametrize("preset", ["default", "seed-001", "seed-000"])
def test_design_matrices_equal_the_jacobian_of_the_rig_dynamics(preset):
    p = params.load(preset)
    vm = model.voltage_model(p.cartpole, p.drive)
    eps = 1e-6
    A = np.zeros((4, 4))
    for j in range(4):
        dx = np.zeros(4)
        dx[j] = eps
        A[:, j] = (_rig_derivative(p, dx, 0.0) - _rig_derivative(p, -dx, 0.0)) / (2 * eps)
    B = (_rig_derivative(p, np.zeros(4), eps) - _rig_derivative(p, np.zeros(4), -eps)) / (2 * eps)
    np.testing.assert_allclose(A, vm.A, rtol=1e-6, atol=1e-6)
    np.testing.assert_allclose(B, vm.B.ravel(), rtol=1e-6, atol=1e-6)


def lagrangian_accelerations():
    """theta_dd, x_dd from the Lagrangian of the cart-pole (sympy), as numeric functions."""
    t = sp.symbols("t")
    M, m, l, J, g, b, F = sp.symbols("M m l J g b F", positive=True)  # noqa: E741 - the seeds' symbol
    x, th = sp.Function("x")(t), sp.Function("theta")(t)
    xc, yc = x + l * sp.sin(th), l * sp.cos(th)  # centre of mass; theta from upright towards +x
    T = (M * x.diff(t) ** 2 + m * (xc.diff(t) ** 2 + yc.diff(t) ** 2) + J * th.diff(t) ** 2) / 2
    V = m * g * yc
    L = T - V
    eqs = [
        sp.Eq(L.diff(x.diff(t)).diff(t) - L.diff(x), F - b * x.diff(t)),
        sp.Eq(L.diff(th.diff(t)).diff(t) - L.diff(th), 0),
    ]
    xdd, thdd = sp.symbols("xdd thdd")
    subs = {x.diff(t, 2): xdd, th.diff(t, 2): thdd}
    sol = sp.solve([e.subs(subs) for e in eqs], [xdd, thdd], dict=True)[0]
    q, qd, xd = sp.symbols("q qd xd")
    rep = {th.diff(t): qd, x.diff(t): xd}
    rep2 = {th: q}
    args = (M, m, l, J, g, b, F, q, qd, xd)
    f_th = sp.lambdify(args, sol[thdd].subs(rep).subs(rep2))
    f_x = sp.lambdify(args, sol[xdd].subs(rep).subs(rep2))
    return f_th, f_x


def test_newton_euler_equations_agree_with_a_lagrangian_derivation():
    f_th, f_x = lagrangian_accelerations()
    rng = np.random.default_rng(1)
    for preset in ("seed-001", "seed-000", "default"):
        cp = params.load(preset).cartpole
        c = coefficients(cp)
        for _ in range(25):
            theta, theta_dot, x_dot, force = rng.uniform([-math.pi, -8, -2, -20], [math.pi, 8, 2, 20])
            thdd, xdd = accelerations(c, theta, theta_dot, x_dot, force)
            args = (cp.M, cp.m, cp.l, cp.J, cp.g, cp.b, force, theta, theta_dot, x_dot)
            assert thdd == pytest.approx(f_th(*args), rel=1e-9, abs=1e-9)
            assert xdd == pytest.approx(f_x(*args), rel=1e-9, abs=1e-9)
