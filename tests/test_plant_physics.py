"""The rig's friction, armature current and current limit, as specifications of the plant's behaviour.

Cart: it sticks exactly (x_dot == 0, x unchanged) while the force needed to hold it is below stiction,
slides against the Coulomb force otherwise, and a sliding cart stops in finite time without creeping.
Pivot: dry friction decays a swing linearly, viscous friction exponentially. Armature: the current is
an integrated state that agrees with a stiff reference solver; the amplifier's current limit holds.
"""

from __future__ import annotations

import dataclasses
import math
import uuid

import numpy as np
import pytest
from hypothesis import given, settings
from hypothesis import strategies as st

from firmware_sim.plant import Plant, accelerations, back_emf, coefficients, motor_force, quasi_static_current
from firmware_sim.rig import Rig
from hil import params
from hil.protocol import DriverStatus, MotorCommand, default_codec
from hil.transport import BusOptions, FrameIO, open_bus

COUNT = 22.75e-6  # one cart encoder count [m]
HANGING = math.pi


def rig(*sets: str, L: float | None = None) -> params.RigParams:
    """The default rig with ``--set`` style overrides (and optionally another inductance)."""
    p = params.override(params.load("default"), list(sets))
    return p if L is None else dataclasses.replace(p, drive=dataclasses.replace(p.drive, L=L))


def energy(p: params.RigParams, pl: Plant) -> float:
    """Mechanical energy [J] (cart with reflected rotor, pendulum) plus the armature's magnetic energy."""
    cp, s = p.cartpole, pl.s
    vx = s.x_dot + cp.l * math.cos(s.theta) * s.theta_dot
    vy = -cp.l * math.sin(s.theta) * s.theta_dot
    return (0.5 * (cp.M + p.drive.reflected_mass) * s.x_dot**2 + 0.5 * cp.m * (vx**2 + vy**2)
            + 0.5 * cp.J * s.theta_dot**2 + cp.m * cp.g * cp.l * math.cos(s.theta) + 0.5 * p.drive.L * s.current**2)


def effective_cart_mass(p: params.RigParams) -> float:
    """The cart's inertia [kg] at the first instant, pendulum hanging or upright at rest: a11 - (m l)^2 / jp."""
    cp = p.cartpole
    ml, jp = cp.m * cp.l, cp.J + cp.m * cp.l**2
    return cp.M + cp.m + p.drive.reflected_mass - ml * ml / jp


def run(pl: Plant, seconds: float, voltage: float = 0.0, force: float = 0.0, dt: float = 1e-3) -> np.ndarray:
    """Advance in steps of dt; rows of (t, theta, theta_dot, x, x_dot, i)."""
    rows = []
    for _ in range(round(seconds / dt)):
        pl.advance(dt, voltage, force)
        s = pl.s
        rows.append((s.t, s.theta, s.theta_dot, s.x, s.x_dot, s.current))
    return np.array(rows)


# -- cart stick/slip -------------------------------------------------------------------------------------

@settings(max_examples=8, deadline=None)
@given(st.floats(-0.98, 0.98))
def test_a_steady_force_below_stiction_leaves_the_cart_exactly_at_rest(fraction):
    p = rig("cartpole.coulomb=1.0", "cartpole.stiction=1.5")
    pl = Plant(p, theta0=HANGING, x0=0.05)
    out = run(pl, 3.0, force=fraction * 1.5)
    assert np.all(out[:, 3] == 0.05) and np.all(out[:, 4] == 0.0)
    assert pl.s.stuck


def test_a_voltage_below_breakaway_leaves_the_cart_at_rest_and_the_current_flows():
    p = rig("cartpole.coulomb=1.0", "cartpole.stiction=2.0")
    pl = Plant(p, theta0=HANGING)
    out = run(pl, 2.0, voltage=0.9 * 2.0 / p.drive.force_per_volt)
    assert np.all(out[:, 3] == 0.0)
    assert pl.s.current == pytest.approx(0.9 * 2.0 / p.drive.force_per_volt / p.drive.R, rel=1e-9)


def test_a_force_above_stiction_moves_the_cart_against_the_coulomb_force():
    p = rig("cartpole.coulomb=1.0", "cartpole.stiction=1.5")
    pl = Plant(p, theta0=HANGING)
    run(pl, 0.002, force=1.6)
    assert pl.s.x_dot > 0 and not pl.s.stuck
    # the first 0.1 ms: a = (F - F_c) / effective mass, back-EMF not yet felt
    pl = Plant(p, theta0=HANGING)
    pl.advance(1e-4, 0.0, 1.6)
    assert pl.s.x_dot / 1e-4 == pytest.approx((1.6 - 1.0) / effective_cart_mass(p), rel=0.02)


@settings(max_examples=6, deadline=None)
@given(st.floats(0.05, 0.6), st.sampled_from([-1, 1]), st.floats(0.2, 2.0))
def test_a_sliding_cart_without_force_stops_in_finite_time_and_does_not_creep(speed, direction, coulomb):
    p = rig(f"cartpole.coulomb={coulomb}", f"cartpole.stiction={1.3 * coulomb}", "cartpole.pivot_damping=0.0024")
    pl = Plant(p, theta0=HANGING)
    pl.s.x_dot = direction * speed
    out = run(pl, 1.0)  # the slowest corner (0.6 m/s against 0.2 N) stops after 0.55 s
    stopped = np.flatnonzero(out[:, 4] == 0.0)
    assert stopped.size, "the cart never stopped"
    x_stop = out[stopped[0], 3]
    assert np.all(out[stopped[0]:, 4] == 0.0)  # once stopped it stays stopped
    later = run(pl, 5.0)
    assert np.all(np.abs(later[:, 3] - x_stop) < COUNT) and np.all(later[:, 3] == x_stop)
    assert pl.s.stuck


def test_the_stopping_point_is_located_inside_the_substep():
    """A bare cart (1 mg pendulum, no b, no motor) against Coulomb friction stops exactly where v^2 = 2 a d says.

    The stop falls between substeps (t = 0.33 s); RK4 is exact for constant deceleration, so any error
    would be the crossing's location.
    """
    p = rig("cartpole.b=0", "cartpole.coulomb=1.0", "cartpole.m=1e-6", "cartpole.J=1e-9", "cartpole.g=1e-6")
    p = dataclasses.replace(p, drive=dataclasses.replace(p.drive, Kt=1e-12, Ke=0.0, L=0.0, rotor_inertia=0.0))
    pl = Plant(p, theta0=0.0)
    pl.s.x_dot = 0.3
    run(pl, 1.0)
    assert pl.s.x_dot == 0.0 and pl.s.stuck
    assert pl.s.x == pytest.approx(0.3**2 / (2 * 1.0 / effective_cart_mass(p)), abs=1e-3 * COUNT)


def test_a_cart_stuck_under_a_falling_pendulum_breaks_away_when_the_reaction_exceeds_stiction():
    """While stuck, the pendulum still falls; the cart holds until m l (theta_dot^2 sin - cos theta_dd) > stiction."""
    p = rig("cartpole.coulomb=0.5", "cartpole.stiction=0.8")
    pl = Plant(p, theta0=0.05)
    out = run(pl, 1.0)
    moved = np.flatnonzero(out[:, 4] != 0.0)
    assert moved.size and moved[0] > 10  # it held for a while, the pendulum moving above it
    assert out[moved[0] - 1, 1] > 0.05  # the pendulum had fallen further before the cart let go


def test_at_an_end_stop_a_sticky_cart_leaves_only_when_pulled_away_harder_than_stiction():
    p = rig("cartpole.coulomb=1.0", "cartpole.stiction=1.5", "cartpole.pivot_damping=0.01")
    pl = Plant(p, x0=0.3, theta0=HANGING)
    run(pl, 0.5, voltage=10.0)
    run(pl, 3.0)  # the swing the impact started dies down
    assert pl.s.at_stop == 1 and pl.s.stuck
    run(pl, 1.0, voltage=-1.4 / p.drive.force_per_volt)
    assert pl.s.x == p.track.length / 2 and pl.s.stuck
    run(pl, 0.3, voltage=-1.7 / p.drive.force_per_volt)
    assert pl.s.at_stop == 0 and pl.s.x_dot < 0


# -- pivot friction --------------------------------------------------------------------------------------

def swing_peaks(out: np.ndarray) -> np.ndarray:
    """|theta - pi| at the turning points (theta_dot changes sign) of a hanging pendulum's swing."""
    peaks, last = [], 0
    for k in range(len(out)):
        sign = int(np.sign(out[k, 2]))
        if sign and last and sign != last:
            peaks.append(abs(out[k, 1] - HANGING))
        if sign:
            last = sign
    return np.array(peaks)


HELD_CART = ("cartpole.coulomb=100", "cartpole.stiction=100")  # the cart never moves: a fixed pivot


def test_dry_pivot_friction_decays_a_swing_linearly_and_then_holds_it_exactly():
    tc = 2e-3
    p = rig(*HELD_CART, f"cartpole.pivot_coulomb={tc}")
    cp = p.cartpole
    pl = Plant(p, theta0=HANGING + 0.15)
    out = run(pl, 20.0)
    peaks = swing_peaks(out)
    steps = -np.diff(peaks)
    expected = 2 * tc / (cp.m * cp.g * cp.l)  # amplitude lost per half swing (small angles)
    assert len(steps) > 5
    assert np.all(np.abs(steps / expected - 1) < 0.03)  # constant steps: linear decay
    assert pl.s.pivot_stuck and pl.s.theta_dot == 0.0
    theta_rest = pl.s.theta
    rest = run(pl, 10.0)
    assert np.all(rest[:, 1] == theta_rest)  # no creep over 10 s


def test_viscous_pivot_friction_decays_a_swing_exponentially():
    bp = 2.4e-3  # the IP02 long pendulum's figure
    p = rig(*HELD_CART, f"cartpole.pivot_damping={bp}")
    cp = p.cartpole
    pl = Plant(p, theta0=HANGING + 0.1)
    peaks = swing_peaks(run(pl, 8.0))
    ratios = peaks[1:] / peaks[:-1]
    jp = cp.J + cp.m * cp.l**2
    sigma, w0 = bp / (2 * jp), math.sqrt(cp.m * cp.g * cp.l / jp)
    expected = math.exp(-sigma * math.pi / math.sqrt(w0**2 - sigma**2))  # per half period
    assert len(ratios) > 10
    assert np.all(np.abs(ratios / expected - 1) < 0.01)  # constant ratio: exponential decay


# -- energy ----------------------------------------------------------------------------------------------

@settings(max_examples=10, deadline=None)
@given(st.floats(-math.pi, math.pi), st.floats(-6, 6), st.floats(-1, 1), st.booleans())
def test_with_friction_and_0_v_the_energy_never_increases(theta0, theta_dot0, x_dot0, inductance):
    p = rig("cartpole.coulomb=0.4", "cartpole.stiction=0.6", "cartpole.pivot_damping=0.002",
            "cartpole.pivot_coulomb=0.003", L=180e-6 if inductance else 0.0)
    pl = Plant(p, theta0=theta0)
    pl.s.theta_dot, pl.s.x_dot = theta_dot0, x_dot0
    e = [energy(p, pl)]
    for _ in range(1500):
        pl.advance(1e-3, 0.0)
        e.append(energy(p, pl))
    assert np.all(np.diff(e) <= 1e-9)  # integration error stays below a nanojoule a millisecond


def test_without_friction_energy_is_conserved_to_rk4_accuracy():
    p = rig("cartpole.b=0")
    p = dataclasses.replace(p, drive=dataclasses.replace(p.drive, Ke=0.0, Kt=1e-12, L=0.0, rotor_inertia=0.0))
    pl = Plant(p, theta0=2.5)
    e0 = energy(p, pl)
    run(pl, 1.0)
    assert energy(p, pl) == pytest.approx(e0, rel=1e-6)


# -- the armature current --------------------------------------------------------------------------------

def test_with_the_cart_held_the_current_is_the_exact_exponential_response():
    """With x_dot = 0 the armature is a pure RL circuit: i = V/R (1 - exp(-t R/L)), integrated exactly."""
    p = rig(*HELD_CART)
    d = p.drive
    pl = Plant(p, theta0=HANGING)
    for k in range(1, 41):
        pl.advance(2.5e-5, 3.0)  # steps well below and (max_step 0.25 ms) above tau = 69 us
        assert pl.s.current == pytest.approx(3.0 / d.R * -math.expm1(-k * 2.5e-5 * d.R / d.L), rel=1e-12, abs=1e-15)
    pl.advance(0.05, 3.0)
    assert pl.s.current == pytest.approx(3.0 / d.R, rel=1e-12)


class FrozenEmfPlant(Plant):
    """The integrator before the current became an integrated state (3b948c3): exact exponential for i
    over each substep with the back-EMF frozen at the substep's start, the mean current as a constant force."""

    def advance(self, dt: float, voltage: float, disturbance: float = 0.0) -> None:
        """Its own substeps one at a time (the plant's frictionless advance runs the written-out step inline)."""
        n = max(1, math.ceil(dt / self.max_step - 1e-9))
        for _ in range(n):
            self._substep(dt / n, voltage, disturbance)

    def _substep(self, h: float, voltage: float, disturbance: float) -> None:
        s, d = self.s, self.drive
        i_ss = quasi_static_current(d, voltage, s.x_dot)
        tau = d.L / d.R
        decay = math.exp(-h / tau)
        force = motor_force(d, i_ss + (s.current - i_ss) * tau / h * (1.0 - decay)) + disturbance
        s.current = i_ss + (s.current - i_ss) * decay
        th, w, x, v = s.mech
        a1, b1 = accelerations(self.coef, th, w, v, force)
        th2, w2, v2 = th + 0.5 * h * w, w + 0.5 * h * a1, v + 0.5 * h * b1
        a2, b2 = accelerations(self.coef, th2, w2, v2, force)
        th3, w3, v3 = th + 0.5 * h * w2, w + 0.5 * h * a2, v + 0.5 * h * b2
        a3, b3 = accelerations(self.coef, th3, w3, v3, force)
        th4, w4, v4 = th + h * w3, w + h * a3, v + h * b3
        a4, b4 = accelerations(self.coef, th4, w4, v4, force)
        k = h / 6.0
        s.theta, s.theta_dot = th + k * (w + 2 * w2 + 2 * w3 + w4), w + k * (a1 + 2 * a2 + 2 * a3 + a4)
        s.x, s.x_dot = x + k * (v + 2 * v2 + 2 * v3 + v4), v + k * (b1 + 2 * b2 + 2 * b3 + b4)
        s.t += h


def step_profile(t: float) -> float:
    """Voltage steps that drive the cart back and forth [V]."""
    return 6.0 if t < 0.05 else -6.0 if t < 0.1 else 3.0


def errors_against_radau(plant_type: type[Plant]) -> tuple[float, float]:
    """Max |i - i_ref| [A] and |x - x_ref| [m] over 0.2 s of voltage steps, 1 ms samples, against Radau."""
    from scipy.integrate import solve_ivp

    p = rig()
    d = p.drive
    c = coefficients(p.cartpole, d.reflected_mass)
    kf, ke = motor_force(d, 1.0), back_emf(d, 1.0)

    def f(t: float, y: np.ndarray, v_in: float) -> list[float]:
        th, w, _, v, i = y
        a, b = accelerations(c, th, w, v, kf * i)
        return [w, a, v, b, (v_in - d.R * i - ke * v) / d.L]

    y = np.array([3.0, 0.0, 0.0, 0.0, 0.0])  # swinging down near hanging: nothing diverges
    pl = plant_type(p, theta0=3.0)
    err_i = err_x = 0.0
    for k in range(200):
        v_in = step_profile(k * 1e-3)
        y = solve_ivp(f, (k * 1e-3, (k + 1) * 1e-3), y, method="Radau", rtol=1e-11, atol=1e-13, args=(v_in,)).y[:, -1]
        pl.advance(1e-3, v_in)
        err_i, err_x = max(err_i, abs(pl.s.current - y[4])), max(err_x, abs(pl.s.x - y[2]))
    return err_i, err_x


def test_the_current_and_the_motion_agree_with_a_stiff_solver_and_better_than_the_frozen_back_emf():
    new_i, new_x = errors_against_radau(Plant)
    old_i, old_x = errors_against_radau(FrozenEmfPlant)
    # measured: new 7e-5 A, 7e-7 m; frozen back-EMF 3.9e-3 A, 7.8e-6 m (peak current 2.9 A)
    assert new_i < 5e-4 and new_x < 3e-6
    assert new_i < old_i / 10 and new_x < old_x / 3


# -- the current limit -----------------------------------------------------------------------------------

@pytest.mark.parametrize("inductance", [0.0, 180e-6])
def test_the_current_limit_holds_at_stall_and_reduces_the_force(inductance):
    p = rig("driver.current_limit=2.0", L=inductance)
    stall = 10.0 / p.drive.R
    assert stall == pytest.approx(3.85, abs=0.01)  # what it would draw without the limit
    pl = Plant(p, theta0=HANGING)
    out = run(pl, 0.3, voltage=10.0, dt=2.5e-5)
    assert np.all(np.abs(out[:, 5]) <= 2.0 + 1e-12)
    assert out[:400, 5].max() == 2.0 and pl.s.x > 0
    pl = Plant(p, theta0=HANGING)
    pl.advance(0.002, 10.0)
    assert pl.s.current_limited and pl.s.current == 2.0
    assert pl.s.x_dot / 0.002 == pytest.approx(motor_force(p.drive, 2.0) / effective_cart_mass(p), rel=0.05)


def test_below_the_limit_the_current_is_not_limited():
    p = rig("driver.current_limit=2.0")
    pl = Plant(p, theta0=HANGING)
    pl.advance(0.01, 3.0)  # 1.15 A at stall
    assert not pl.s.current_limited and 0 < pl.s.current < 1.2


def test_the_driver_status_reports_the_current_limit():
    p = rig("driver.current_limit=2.0")
    ch = uuid.uuid4().hex
    a, b = open_bus(BusOptions.virtual(ch)), open_bus(BusOptions.virtual(ch))
    try:
        r = Rig(p, FrameIO(a, time_source=lambda: 0.0), theta0=HANGING)
        r.driver.on_command(MotorCommand(0.0, False, 0), now=0.0)
        statuses: list[DriverStatus] = []
        for k in range(1, 61):
            now = k * 1e-3
            if k % 10 == 1:  # enabled from 21 ms on
                r.driver.on_command(MotorCommand(10.0, k > 20, (k // 10 + 1) % 16), now=now)
            r.tick(now)
            while (msg := b.recv(0.0)) is not None:
                rec = default_codec().decode(msg.arbitration_id, msg.data)
                if isinstance(rec, DriverStatus):
                    statuses.append(rec)
    finally:
        a.shutdown()
        b.shutdown()
    driven = [s for s in statuses if s.enabled]
    assert driven and all(s.current_limited and abs(s.current - 2.0) <= 1e-3 for s in driven)
    assert all(abs(s.current) <= 2.0 + 1e-3 for s in statuses)
    assert not statuses[0].enabled and not statuses[0].current_limited  # before the enable: 0 V, no current


# -- all new parameters 0: yesterday's plant -------------------------------------------------------------

def catch(plant: Plant, K: np.ndarray, seconds: float = 2.0) -> np.ndarray:
    """State feedback u = -K y at 1 kHz (ZOH, clamped to 10 V) on the true state; rows of (theta, x, i)."""
    rows = []
    for _ in range(round(seconds / 1e-3)):
        s = plant.s
        u = float(np.clip(-K @ np.array(s.mech), -10.0, 10.0))
        plant.advance(1e-3, u)
        rows.append((plant.s.theta, plant.s.x, plant.s.current))
    return np.array(rows)


def test_with_all_new_parameters_0_a_catch_follows_the_old_trajectory():
    from hil.control.design import make_design

    p = rig()
    K = make_design(p).K_d.reshape(-1)
    new, old = catch(Plant(p, theta0=0.1), K), catch(FrozenEmfPlant(p, theta0=0.1), K)
    assert abs(new[:, 0]).max() > 0.09 and abs(new[-1, 0]) < 0.01  # it is a catch
    # measured: |d theta| 1.8e-5 rad, |d x| 8.9e-6 m, |d i| 3.4e-3 A (of 3.1 A): the current now sees
    # the back-EMF change within each substep, which the old scheme froze
    assert np.abs(new[:, 0] - old[:, 0]).max() < 1e-4
    assert np.abs(new[:, 1] - old[:, 1]).max() < 3e-5
    assert np.abs(new[:, 2] - old[:, 2]).max() < 0.01
    # without inductance the scheme did not change at all: the same trajectory to rounding
    p0 = rig(L=0.0)
    assert np.abs(catch(Plant(p0, theta0=0.1), K) - catch(FrozenEmfPlantL0(p0, theta0=0.1), K)).max() < 1e-9


class FrozenEmfPlantL0(Plant):
    """The old L = 0 substep: classical RK4 with the force f0 - kd x_dot at every stage."""

    def _substep(self, h: float, voltage: float, disturbance: float) -> None:
        s, d = self.s, self.drive
        f0, kd = motor_force(d, voltage / d.R) + disturbance, motor_force(d, back_emf(d, 1.0) / d.R)
        th, w, x, v = s.mech
        a1, b1 = accelerations(self.coef, th, w, v, f0 - kd * v)
        th2, w2, v2 = th + 0.5 * h * w, w + 0.5 * h * a1, v + 0.5 * h * b1
        a2, b2 = accelerations(self.coef, th2, w2, v2, f0 - kd * v2)
        th3, w3, v3 = th + 0.5 * h * w2, w + 0.5 * h * a2, v + 0.5 * h * b2
        a3, b3 = accelerations(self.coef, th3, w3, v3, f0 - kd * v3)
        th4, w4, v4 = th + h * w3, w + h * a3, v + h * b3
        a4, b4 = accelerations(self.coef, th4, w4, v4, f0 - kd * v4)
        k = h / 6.0
        s.theta, s.theta_dot = th + k * (w + 2 * w2 + 2 * w3 + w4), w + k * (a1 + 2 * a2 + 2 * a3 + a4)
        s.x, s.x_dot = x + k * (v + 2 * v2 + 2 * v3 + v4), v + k * (b1 + 2 * b2 + 2 * b3 + b4)
        s.current = quasi_static_current(d, voltage, s.x_dot)
        s.t += h


# -- the compiled right-hand side ------------------------------------------------------------------------

finite = st.floats(-50.0, 50.0, allow_nan=False)


@settings(max_examples=300, deadline=None)
@given(th=st.floats(-7.0, 7.0), w=finite, v=st.floats(-3.0, 3.0), i=st.floats(-5.0, 5.0),
       voltage=st.floats(-24.0, 24.0), disturbance=st.floats(-5.0, 5.0), cart=st.sampled_from([-1, 0, 1]),
       pivot=st.sampled_from([-1, 0, 1]), inductance=st.sampled_from([0.0, 180e-6]),
       limit=st.sampled_from([0.0, 2.0]))
def test_the_compiled_accelerations_are_the_equations_of_motion_bit_for_bit(th, w, v, i, voltage, disturbance, cart,
                                                                              pivot, inductance, limit):
    """The integrator's bound right-hand side and mode_accelerations under the drive's force agree exactly."""
    from firmware_sim.plant import compile_accelerations, mode_accelerations

    p = rig("cartpole.coulomb=0.4", "cartpole.stiction=0.6", "cartpole.pivot_damping=0.002",
            "cartpole.pivot_coulomb=0.001", f"driver.current_limit={limit}", L=inductance)
    pl = Plant(p)
    force = pl._force(voltage, disturbance, v, i)
    want = mode_accelerations(pl.coef, pl.fr, th, w, v, force, cart, pivot)
    got = compile_accelerations(pl.coef, pl.fr, pl.drive, pl.i_limit)(th, w, v, i, voltage, disturbance, cart, pivot)
    assert got == want


@settings(max_examples=300, deadline=None)
@given(th=st.floats(-7.0, 7.0), w=finite, x=st.floats(-0.3, 0.3), v=st.floats(-3.0, 3.0), i=st.floats(-5.0, 5.0),
       voltage=st.floats(-24.0, 24.0), disturbance=st.floats(-5.0, 5.0), h=st.floats(1e-6, 2e-3),
       inductance=st.sampled_from([0.0, 180e-6]), limit=st.sampled_from([0.0, 2.0]))
def test_the_written_out_step_without_dry_friction_is_the_general_step(th, w, x, v, i, voltage, disturbance, h,
                                                                        inductance, limit):
    """The step the integrator takes when no joint can stick equals the general step with both joints sliding."""
    p = rig("cartpole.pivot_damping=0.002", f"driver.current_limit={limit}", L=inductance)
    pl = Plant(p)
    y = (th, w, x, v, i)
    modes = (-1 if v < 0 else 1, -1 if w < 0 else 1)
    assert pl._free_step(y, h, voltage, disturbance) == pl._step(y, h, voltage, disturbance, modes)  # bit for bit


@given(x=st.floats(-1e3, 1e3), theta=st.floats(-1e5, 1e5))
def test_the_encoder_counts_are_the_floored_calibration_wrapped_at_the_dbc_width(x, theta):
    from firmware_sim.encoder import to_counts, wrap_signed

    enc = rig().encoders
    cart = wrap_signed(math.floor((x - enc.cart_offset_m) / (enc.cart_sign * enc.cart_m_per_count)))
    pend = wrap_signed(math.floor((theta - enc.pend_offset_rad) / (enc.pend_sign * enc.pend_rad_per_count)))
    assert to_counts(enc, x, theta) == (cart, pend)


@settings(max_examples=60, deadline=None)
@given(th=st.floats(-0.5, 0.5), w=st.floats(-3.0, 3.0), x=st.floats(-0.4, 0.4), v=st.floats(-3.0, 3.0),
       voltage=st.floats(-24.0, 24.0), dt=st.floats(1e-5, 5e-3), inductance=st.sampled_from([0.0, 180e-6]),
       limit=st.sampled_from([0.0, 2.0]))
def test_one_advance_is_its_substeps_one_by_one_through_end_stop_impacts(th, w, x, v, voltage, dt, inductance, limit):
    """The frictionless advance keeps the state in locals between substeps: the same numbers as substeps taken
    one at a time, bit for bit, including a cart that hits an end stop and rests against it."""
    p = rig(f"driver.current_limit={limit}", L=inductance)
    one, many = Plant(p, theta0=th, x0=x), Plant(p, theta0=th, x0=x)
    for pl in (one, many):
        pl.s.theta_dot, pl.s.x_dot = w, v
    for _ in range(30):
        one.advance(dt, voltage)
        n = max(1, math.ceil(dt / many.max_step - 1e-9))
        for _ in range(n):
            many._substep(dt / n, voltage, 0.0)
        assert dataclasses.astuple(one.s) == dataclasses.astuple(many.s)


@settings(max_examples=200, deadline=None)
@given(h=st.floats(1e-7, 5e-3))
def test_the_electrical_factors_of_a_substep_are_phis_closed_forms_bit_for_bit(h):
    """The substep's exponential factors, written out for speed, are the same numbers as :func:`phi` gives."""
    from firmware_sim.plant import phi

    pl = Plant(rig(L=180e-6))
    d = pl.drive
    z = -h * d.R / d.L
    p1, p2, p3 = phi(z)
    e2 = math.exp(0.5 * z)
    assert pl._phis(h) == (e2, phi(0.5 * z)[0], e2 * e2, p1 - 3.0 * p2 + 4.0 * p3, 2.0 * p2 - 4.0 * p3, 4.0 * p3 - p2)
