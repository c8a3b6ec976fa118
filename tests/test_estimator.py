"""The estimator's steady steps in plain floats behave as filterpy's steady steps do."""

from __future__ import annotations

import functools

import numpy as np
from hypothesis import given, settings
from hypothesis import strategies as st

from hil import params
from hil.control.design import make_design
from hil.control.estimator import StateEstimator, compile_steady


@functools.cache
def design(friction: str):
    """The default rig's design with the observer (5 states) or without friction compensation (4)."""
    return make_design(params.load("default", [f"control.friction={friction!r}"]), kind="voltage", rate=1000.0)


# one cycle: a sample (theta [rad], x [m]) or none (lost), then the command u [V]
cycles = st.lists(st.tuples(st.none() | st.tuples(st.floats(-0.3, 0.3), st.floats(-0.3, 0.3)),
                            st.floats(-12.0, 12.0)), min_size=1, max_size=300)


def run(est: StateEstimator, start: tuple[float, float], seq) -> list[tuple[float, ...]]:
    """Estimates (the state, the force, the NIS) after each cycle of ``seq``."""
    est.update(*start)
    out = []
    for sample, u in seq:
        if sample is None:
            est.skip_update()
        else:
            est.update(*sample)
        est.predict(u)
        out.append((*est.state, est.disturbance, est.nis))
    return out


@settings(max_examples=40, deadline=None)
@given(friction=st.sampled_from(["observer", "none"]), transient=st.sampled_from([0, 1, 5]),
       start=st.tuples(st.floats(-0.3, 0.3), st.floats(-0.3, 0.3)), seq=cycles)
def test_the_float_path_agrees_with_filterpy_on_any_sequence(friction, transient, start, seq):
    d = design(friction)
    floats = run(StateEstimator(d, transient=transient), start, seq)
    numpy = run(StateEstimator(d, transient=transient, float_path=False), start, seq)
    np.testing.assert_allclose(np.array(floats), np.array(numpy), rtol=1e-9, atol=1e-12)


def test_a_restart_goes_back_to_the_full_covariance_update_and_forgets_the_float_state():
    est = StateEstimator(design("observer"), transient=3)
    run(est, (0.1, 0.05), [((0.1, 0.05), 1.0)] * 10)
    assert est.steady
    est.reset(-0.2, 0.1)
    assert not est.steady
    assert est.state == (-0.2, 0.0, 0.1, 0.0) and est.x == (-0.2, 0.0, 0.1, 0.0, 0.0)


@settings(deadline=None)
@given(st.lists(st.floats(-10, 10), min_size=16, max_size=16), st.floats(-5, 5), st.floats(-1, 1),
       st.floats(-1, 1), st.floats(-10, 10))
def test_compiled_steps_are_the_matrix_formulas(entries, u, z0, z1, scale):
    F = np.array(entries).reshape(4, 4)
    B = np.array([[scale], [0.0], [1.0], [-scale]])
    H = np.array([[1.0, 0, 0, 0], [0, 0, 1.0, 0]])
    K = F[:, :2] / 7.0
    update, predict = compile_steady(F, B, H, K)
    x = (0.3, -1.0, 0.02, 0.5)
    xv = np.array(x).reshape(4, 1)
    np.testing.assert_allclose(predict(x, u), (F @ xv + B * u).ravel(), rtol=1e-12, atol=1e-11)
    got, y0, y1 = update(x, z0, z1)
    y = np.array([[z0], [z1]]) - H @ xv
    np.testing.assert_allclose((y0, y1), y.ravel(), rtol=1e-12, atol=1e-15)
    np.testing.assert_allclose(got, (xv + K @ y).ravel(), rtol=1e-12, atol=1e-11)
