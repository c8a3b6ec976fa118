"""LQR and Kalman design: analytic cases, the seed's design, and refusal of designs that must not run."""

from __future__ import annotations

import numpy as np
import pytest

from hil import params
from hil.control import design, model
from hil.errors import DesignError

SEED001_PRINTED_K = [-82.4246, -10.7034, -10.0000, -11.8512]


def test_scalar_integrator_lqr_is_sqrt_q_over_r():
    # x' = u, cost q x^2 + r u^2: Riccati S = sqrt(q r), K = S / r = sqrt(q / r)
    for q, r in [(1.0, 1.0), (4.0, 0.25), (250.0, 0.1)]:
        K = design.lqr_continuous(np.zeros((1, 1)), np.ones((1, 1)), np.array([[q]]), np.array([[r]]))
        assert K[0, 0] == pytest.approx(np.sqrt(q / r))


def test_seed_001_lqr_gain_from_its_own_matrices():
    p = params.override(params.load("seed-001"), ["cartpole.b=0"])
    d = design.make_design(p, kind="force", rate=1000)
    K = d.K_c.ravel()
    # the cart-position gain is -sqrt(Q33 / R) exactly (a double integrator's LQR) ...
    assert K[2] == pytest.approx(-10.0, abs=1e-6)
    # ... and lqr(A, B, Q, R) gives theta gain -84.36, where the note prints -82.42
    assert pytest.approx([-84.3645, -10.6776, -10.0, -11.8896], abs=2e-3) == K
    assert abs(K[0] - SEED001_PRINTED_K[0]) > 1.5
    assert np.all(d.poles_c.real < 0)


def test_discrete_gain_converges_to_the_continuous_one_as_the_rate_rises():
    p = params.load("default")
    gaps = [np.abs(design.make_design(p, rate=r).K_d - design.make_design(p, rate=r).K_c).max()
            for r in (100.0, 1000.0, 10000.0)]
    assert gaps[0] > gaps[1] > gaps[2]
    assert gaps[2] < 0.01 * np.abs(design.make_design(p, rate=10000.0).K_c).max()


def test_closed_loops_are_stable_and_the_filter_converges():
    d = design.make_design(params.load("default"), rate=200)
    assert np.all(np.abs(d.poles_d) < 1)
    assert np.all(np.abs(d.estimator_poles) < 1)
    # the steady Kalman gain is the filterpy-style update gain: x += K_f (z - C x)
    assert d.K_f.shape == (4, 2)
    assert np.allclose(d.L_pred, d.Ad @ d.K_f, atol=1e-9)


def test_controllability_and_observability_checks():
    A = np.array([[0.0, 1.0], [0.0, 0.0]])
    assert design.controllable(A, np.array([[0.0], [1.0]]))
    assert not design.controllable(A, np.array([[1.0], [0.0]]))
    assert design.observable(A, np.array([[1.0, 0.0]]))
    assert not design.observable(A, np.array([[0.0, 1.0]]))


def test_a_design_that_cannot_be_controlled_is_refused(monkeypatch):
    stuck = model.LinearModel(A=np.diag([1.0, 0, 0, 0]), B=np.zeros((4, 1)), C=model.C_MEAS, D=np.zeros((2, 1)),
                              input="voltage")
    monkeypatch.setattr(design, "linear_model", lambda p, kind: stuck)
    with pytest.raises(DesignError, match="not controllable"):
        design.make_design(params.load("default"))


def test_bad_weights_are_refused():
    p = params.load("default")
    with pytest.raises(DesignError):
        design.make_design(p, q=(1.0, -1.0, 1.0, 0.0))
    with pytest.raises(DesignError):
        design.make_design(p, r=0.0)


def test_report_is_plain_data_with_the_states_in_order():
    import json

    rep = design.design_report(design.make_design(params.load("seed-001"), kind="force"))
    assert rep["states"] == ["theta", "theta_dot", "x", "x_dot"]
    assert len(rep["K_discrete"]) == 4 and len(rep["kalman_gain"]) == 4
    json.dumps(rep)


def test_a_frozen_design_rebuilds_exactly_and_is_checked():
    import json

    d = design.make_design(params.load("default"), rate=200)
    rep = json.loads(json.dumps(design.design_report(d)))
    back = design.design_from_report(rep)
    for name in ("Ad", "Bd", "K_d", "K_f", "P", "Qn", "Rn"):
        np.testing.assert_allclose(getattr(back, name), getattr(d, name))
    assert back.dt == d.dt and back.model.input == "voltage"
    rep["K_discrete"] = [0.0, 0.0, 0.0, 0.0]  # no feedback: the upright pendulum is unstable
    with pytest.raises(DesignError, match="not stable"):
        design.design_from_report(rep)
    with pytest.raises(DesignError, match="not a design report"):
        design.design_from_report({"A": 1})


# -- friction compensation (docs/friction.md) ---------------------------------------------------------------------
def test_the_observer_is_the_plain_model_plus_a_force_state_that_enters_like_the_drive():
    p = params.load("default")
    d = design.make_design(p)
    o = d.observer
    assert d.friction == "observer" and o is not None
    assert np.allclose(o.Ad[:4, :4], d.Ad) and np.allclose(o.Bd[:4], d.Bd) and o.Bd[4, 0] == 0
    assert o.Ad[4, 4] == 1.0 and np.allclose(o.Ad[4, :4], 0.0)  # a random walk
    # a force of c B is an input of 1: the cancel gain is 1 / (force per volt)
    assert o.cancel_gain == pytest.approx(1.0 / p.drive.force_per_volt, rel=1e-9)
    assert np.all(np.abs(o.poles) < 1)


def test_the_observer_finds_a_constant_force_on_the_cart():
    """The filter's own discrete model with 0.7 N pushing the cart: the estimate converges to 0.7 N."""
    from hil.control.estimator import StateEstimator

    p = params.load("default")
    d = design.make_design(p)
    est = StateEstimator(d)
    x, u, force = np.zeros(4), 0.0, 0.7
    G = d.G_d.ravel()
    est.reset(0.0, 0.0)
    for _ in range(3000):
        est.update(float(x[0]), float(x[2]))
        u = -float(d.K_d.ravel() @ np.array(est.state)) - d.observer.cancel_gain * est.disturbance
        est.predict(u)
        x = d.Ad @ x + d.Bd.ravel() * u + G * force
    assert est.disturbance == pytest.approx(force, rel=0.02)
    assert abs(x[2]) < 1e-4  # cancelled: the cart is back at the centre


def test_the_feedforward_is_the_coulomb_force_as_a_voltage_with_a_deadband_from_the_velocity_noise():
    p = params.load("default", ["control.friction=feedforward", "cartpole.coulomb=0.5"])
    d = design.make_design(p)
    assert d.observer is None
    assert d.coulomb_v == pytest.approx(0.5 / p.drive.force_per_volt)
    assert d.ff_deadband == pytest.approx(design.FF_DEADBAND_SIGMAS * np.sqrt(d.P[3, 3]))


@pytest.mark.parametrize("mode", ["observer", "feedforward", "none"])
def test_a_frozen_design_keeps_its_friction_compensation(mode: str):
    import json

    d = design.make_design(params.load("default", [f"control.friction={mode}", "cartpole.coulomb=0.5"]))
    back = design.design_from_report(json.loads(json.dumps(design.design_report(d))))
    assert (back.friction, back.coulomb_v, back.ff_deadband) == (d.friction, d.coulomb_v, d.ff_deadband)
    if mode == "observer":
        assert np.allclose(back.observer.K_f, d.observer.K_f) and back.observer.cancel_gain == d.observer.cancel_gain
    else:
        assert back.observer is None


def test_an_unknown_friction_mode_is_refused():
    with pytest.raises(params.ParamsError, match=r"control\.friction"):
        params.load("default", ["control.friction=grease"])
