"""The swing-up's physics: the pendulum's energy, how the cart changes it, the law that pumps it to the
upright energy while the cart stays on its track, the voltage for a wanted acceleration, and the angle
observer over the full circle."""

from __future__ import annotations

import math

import numpy as np
import pytest
from scipy.integrate import solve_ivp

from firmware_sim.plant import Plant
from hil import params
from hil.control.swingup import (
    SwingObserver,
    SwingTuning,
    TargetSearch,
    energy,
    energy_rate,
    hanging_energy,
    natural_frequency,
    pivot_inertia,
    track_a_max,
    voltage_for,
    wanted_acceleration,
)

CP = params.load("default").cartpole


def pendulum_rhs(a_of_t):
    """The pendulum driven by a cart acceleration a(t): J_p theta_dd = m g l sin theta - m l cos theta a."""
    jp = pivot_inertia(CP)

    def rhs(t, y):
        th, w = y
        return [w, (CP.m * CP.g * CP.l * math.sin(th) - CP.m * CP.l * math.cos(th) * a_of_t(t)) / jp]

    return rhs


def test_energy_is_zero_upright_and_minus_2mgl_hanging():
    assert energy(CP, 0.0, 0.0) == 0.0
    assert energy(CP, math.pi, 0.0) == pytest.approx(hanging_energy(CP)) == pytest.approx(-2 * CP.m * CP.g * CP.l)
    assert energy(CP, -math.pi, 0.0) == pytest.approx(energy(CP, 3 * math.pi, 0.0))


def test_energy_is_conserved_by_a_free_pendulum_over_several_turns():
    # started hanging with enough speed to go over the top: it spins, turn after turn
    w0 = 1.2 * math.sqrt(-2 * hanging_energy(CP) / pivot_inertia(CP))
    sol = solve_ivp(pendulum_rhs(lambda t: 0.0), (0, 6), [math.pi, w0], rtol=1e-11, atol=1e-12, max_step=1e-2)
    e = np.array([energy(CP, th, w) for th, w in sol.y.T])
    assert (sol.y[0, -1] - math.pi) / (2 * math.pi) > 3  # several turns
    assert np.max(np.abs(e - e[0])) < 1e-8 * abs(hanging_energy(CP))


def test_the_energy_changes_by_the_carts_work_only():
    a = lambda t: 3.0 * math.sin(7.0 * t)  # noqa: E731
    sol = solve_ivp(pendulum_rhs(a), (0, 2), [math.pi - 0.3, 0.0], rtol=1e-11, atol=1e-12, dense_output=True)
    t = np.linspace(0, 2, 4001)
    th, w = sol.sol(t)
    e = np.array([energy(CP, *s) for s in zip(th, w)])
    rate = np.array([energy_rate(CP, thi, wi, a(ti)) for ti, thi, wi in zip(t, th, w)])
    integral = np.concatenate([[0.0], np.cumsum((rate[1:] + rate[:-1]) / 2 * np.diff(t))])
    assert np.max(np.abs((e - e[0]) - integral)) < 1e-6
    assert np.ptp(e) > 0.05  # the cart did work: the check is not trivial


def simulate_law(tune: SwingTuning, seconds: float, theta0: float = math.pi - 0.01, dt: float = 1e-3):
    """The law on the ideal pendulum-on-cart (the cart takes the acceleration asked), zero-order hold."""
    th, w, x, v = theta0, 0.0, 0.0, 0.0
    out = []
    for _ in range(round(seconds / dt)):
        a = wanted_acceleration(CP, tune, th, w, x, v)
        sol = solve_ivp(pendulum_rhs(lambda t, a=a: a), (0, dt), [th, w], rtol=1e-9, atol=1e-11)
        th, w = sol.y[:, -1]
        x, v = x + v * dt + 0.5 * a * dt * dt, v + a * dt
        out.append((th, w, x, v, a))
    return np.array(out)


def test_the_law_pumps_the_pendulum_to_the_upright_energy_and_keeps_the_cart_on_the_track():
    tune = SwingTuning(a_max=0.5 * CP.g, k=6.0, k_x=6.0, k_v=3.0, x_guard=0.25, e0_margin=0.02)
    traj = simulate_law(tune, 12.0)
    e = np.array([energy(CP, th, w) for th, w, *_ in traj])
    depth = -hanging_energy(CP)
    reached = np.nonzero(e > -0.05 * depth)[0]
    assert reached.size, f"never near the upright energy (max E = {e.max():.3f} J, hanging {-depth:.3f} J)"
    assert reached[0] * 1e-3 < 10.0
    assert np.max(np.abs(traj[:, 2])) < 0.25 + 0.02  # the guard brakes in time, at a_max
    assert np.max(np.abs(traj[:, 4])) <= tune.a_max + 1e-12
    # once there it stays near E0 (the law takes out what overshoots)
    assert np.max(e[reached[0]:]) < 0.2 * depth


def test_the_guard_brakes_a_cart_running_outwards():
    tune = SwingTuning(a_max=5.0, k=6.0, k_x=6.0, k_v=3.0, x_guard=0.25, e0_margin=0.02)
    assert wanted_acceleration(CP, tune, math.pi, 0.0, 0.2, 1.5) == -5.0  # needs 0.225 m to stop: brake
    assert wanted_acceleration(CP, tune, math.pi, 0.0, -0.2, -1.5) == 5.0
    # inside: the law acts, as it would on an endless track (here the first push from rest, at a_max)
    endless = SwingTuning(a_max=5.0, k=6.0, k_x=6.0, k_v=3.0, x_guard=1e9, e0_margin=0.02)
    assert wanted_acceleration(CP, tune, math.pi, 0.0, 0.0, 0.1) == wanted_acceleration(CP, endless, math.pi, 0.0,
                                                                                         0.0, 0.1)
    assert wanted_acceleration(CP, tune, math.pi, 0.0, 0.0, -0.1) == wanted_acceleration(CP, endless, math.pi, 0.0,
                                                                                          0.0, -0.1)


@pytest.mark.parametrize("state", [(math.pi - 0.4, 2.0, 0.3), (0.3, -1.0, -0.4), (2.0, 4.0, 0.8)])
@pytest.mark.parametrize("a", [-4.0, 0.0, 3.0])
def test_the_voltage_for_an_acceleration_gives_that_acceleration_on_the_rig(state, a):
    p = params.load("default", ["drive.L=0", "cartpole.coulomb=0.3", "driver.v_limit=100"])
    th, w, v = state
    volts = voltage_for(p.cartpole, p.drive, a, th, w, v)
    plant = Plant(p, theta0=th)
    plant.s.theta_dot, plant.s.x_dot = w, v
    h = 1e-5
    plant.advance(h, volts)
    assert (plant.s.x_dot - v) / h == pytest.approx(a, abs=0.02 + 0.01 * abs(a))


def quantised(theta: float, x: float, p) -> tuple[float, float]:
    q_th, q_x = p.encoders.pend_rad_per_count, p.encoders.cart_m_per_count
    th = (math.floor(theta / q_th) + 0.5) * q_th
    return math.remainder(th, 2 * math.pi), (math.floor(x / q_x) + 0.5) * q_x


def test_the_observer_follows_a_spinning_pendulum_across_the_wrap_without_a_jump():
    p = params.load("default")
    obs = SwingObserver(dt=1e-3)
    omega = 9.0  # rad/s: over a turn every 0.7 s
    thetas = []
    for k in range(4000):
        t = k * 1e-3
        obs.update(*quantised(math.pi + omega * t, 0.01 * math.sin(t), p))
        thetas.append(obs.theta)
    thetas = np.array(thetas)
    assert np.max(np.abs(np.diff(thetas))) < 2 * omega * 1e-3 + 0.01  # no 2 pi jumps
    assert obs.turns == math.floor(omega * 4.0 / (2 * math.pi)) == 5  # whole turns counted
    assert obs.theta_dot == pytest.approx(omega, abs=0.05)
    assert -math.pi <= obs.theta_upright < math.pi


def test_the_observer_rates_are_quantisation_noise_at_rest():
    p = params.load("default")
    obs = SwingObserver(dt=1e-3)
    rng = np.random.default_rng(1)
    rates = []
    for _ in range(3000):
        obs.update(*quantised(math.pi - 0.2 + 1e-4 * rng.standard_normal(), 0.1, p))
        rates.append(obs.theta_dot)
    assert np.std(rates[500:]) < 0.1  # rad/s: the energy error this gives is below 1 % of 2 m g l


def test_the_track_holds_the_pumping_whose_cart_excursion_at_the_pendulums_frequency_fits_the_guard():
    long_pendulum = params.load("default", ["cartpole.l=0.8", "cartpole.J=0.0232533"]).cartpole
    for cp in (CP, long_pendulum):
        w = natural_frequency(cp)
        assert w == pytest.approx(math.sqrt(cp.m * cp.g * cp.l / pivot_inertia(cp)))
        a = track_a_max(cp, 0.2)
        t = np.linspace(0.0, 20 * math.pi / w, 20001)
        x = -a / w**2 * np.sin(w * t)  # the cart under a = a sin(w t), started at the centre moving as it must
        assert np.max(np.abs(x)) == pytest.approx(0.2, rel=1e-6)
    assert track_a_max(long_pendulum, 0.2) < 0.5 * track_a_max(CP, 0.2)  # the slow swing takes a gentle pump


def test_the_target_search_halves_the_margin_after_a_pass_and_bisects_once_a_turn_fell_short():
    search = TargetSearch(0.08)
    assert search.turned_short() == 0.08  # still pumping up: no judgement before a pass over the top
    assert search.passed_over() == pytest.approx(0.04)
    assert search.passed_over() == pytest.approx(0.02)
    assert search.turned_short() == pytest.approx(0.03)  # between the last too slow and too fast
    assert search.passed_over() == pytest.approx(0.025)
    assert search.too_slow == pytest.approx(0.02) and search.too_fast == pytest.approx(0.03)


def test_the_guard_brakes_earlier_by_what_the_cart_runs_in_the_loops_lead():
    ideal = SwingTuning(a_max=5.0, k=6.0, k_x=6.0, k_v=3.0, x_guard=0.25, e0_margin=0.02)
    slow = SwingTuning(a_max=5.0, k=6.0, k_x=6.0, k_v=3.0, x_guard=0.25, e0_margin=0.02, lead=0.08)
    # braking from 1 m/s takes 0.1 m: from 0.14 m it stops inside the 0.25 m guard, unless it first runs on
    # 8 cm for an 80 ms lead
    # (the pendulum swinging so that the law pumps outwards: without the guard the cart would speed up)
    assert wanted_acceleration(CP, ideal, math.pi, 0.5, 0.14, 1.0) > 0.0
    assert wanted_acceleration(CP, slow, math.pi, 0.5, 0.14, 1.0) == -5.0
