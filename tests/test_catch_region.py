"""The catch region: what the design's loop recovers from on the nonlinear rig, and the controller arming only
inside it (with its margin)."""

from __future__ import annotations

import functools
import json

import pytest
from hypothesis import given, settings
from hypothesis import strategies as st

from hil import params
from hil.app.catch_region import catch, with_catch_region
from hil.app.sim import SimConfig, run_sim
from hil.control.catch import CatchRegion, region_from_report, region_report
from hil.control.controller import Controller, Mode, Supervision
from hil.control.design import design_from_report, design_report
from hil.node.rig_io import Reading
from hil.protocol import EncoderSample

from .conftest import cached_design

P = params.load("default")


@functools.cache
def region_design():
    """The default design with its catch region."""
    return with_catch_region(P, cached_design("default"))


def region() -> CatchRegion:
    c = region_design().catch
    assert c is not None
    return c


def test_the_region_holds_upright_and_the_default_catch_and_not_what_the_issue_saw_lost():
    c = region()
    assert c.recovered(0.0, 0.0) and c.recovered(0.2, 0.0) and c.inside(0.2, 0.1)
    assert not c.recovered(0.0, 4.6)  # a pass through upright at 4.6 rad/s: caught, then lost on the cart limit
    assert not c.recovered(0.32, 0.0)  # the default rig's largest recoverable start at rest is about 0.27 rad
    assert c.recovered(0.3, -1.0)  # further out, but swinging back towards upright: held


def test_the_region_is_symmetric_and_the_margin_shrinks_it():
    c = region()
    for th, w in ((0.1, 0.5), (0.25, -1.0), (0.0, 1.2), (0.4, -2.0)):
        assert c.recovered(th, w) == c.recovered(-th, -w)
        if c.inside(th, w):
            assert c.recovered(th, w)
    assert c.max_angle < max(t for t, a, b in zip(c.thetas, c.lo, c.hi) if a <= b)


def test_the_region_edges_are_what_the_nonlinear_catch_says():
    """Just inside an edge the catch holds, just beyond it (a quarter rad/s on) it does not."""
    c = region()
    k = c.thetas.index(0.2)
    assert catch(P, region_design(), 0.2, c.hi[k])[0]
    assert not catch(P, region_design(), 0.2, c.hi[k] + 0.25)[0]


def test_the_region_survives_the_design_json():
    d = design_from_report(json.loads(json.dumps(design_report(region_design()))))
    assert d.catch == region()


@pytest.mark.parametrize("theta0, theta_dot0", [(0.2, 0.0), (-0.15, 0.3), (0.1, -1.0), (0.0, 1.0), (-0.25, 1.5)])
def test_a_catch_from_inside_the_region_succeeds_in_lock_step(theta0: float, theta_dot0: float):
    assert region().inside(theta0, theta_dot0)
    s = run_sim(P, region_design(), SimConfig(duration=4.0, theta0=theta0, theta_dot0=theta_dot0)).summary
    assert s["balanced"] and s["faults"] == [], s["reason"]


def reading(t: float, theta: float, counter: int) -> Reading:
    return Reading(sample=EncoderSample(0, 0, counter % 256), theta=theta, x=0.0, sample_time=t, last_sample_time=t,
                   samples_new=1)


def test_a_fast_pass_through_upright_is_not_armed():
    """4.6 rad/s through upright: inside the old 0.3 rad catch angle for 130 ms, never inside the region."""
    c = Controller(region_design(), Supervision.from_params(P))
    rate, modes = 4.6, set()
    for k in range(1, 200):
        t = k * 0.001
        c.update(t, 0.001, reading(t, -0.4 + rate * t, k))
        modes.add(c.mode)
    assert Mode.BALANCING not in modes and c.balance_start is None


def test_the_same_pass_is_armed_without_a_region():
    """The control: the fixed catch angle alone takes it."""
    c = Controller(cached_design("default"), Supervision.from_params(P))
    for k in range(1, 200):
        t = k * 0.001
        c.update(t, 0.001, reading(t, -0.4 + 4.6 * t, k))
    assert c.balance_start is not None


def test_a_pendulum_passing_upright_fast_in_lock_step_is_not_caught():
    res = run_sim(P, region_design(), SimConfig(duration=1.0, theta0=-0.2, theta_dot0=4.6))
    assert res.summary["faults"] == [] and res.node.ctl.balance_start is None
    assert res.summary["max_abs_theta_rad"] > 0.6  # it went over, unpushed


def test_the_design_says_when_the_driver_cannot_supply_a_catch():
    p = params.load("seed-000", ["driver.current_limit=4"])
    c = with_catch_region(p, cached_design("seed-000"), thetas=(0.0, 0.1, 0.2), rates=(-1.0, 0.0, 1.0), refine=0).catch
    assert c is not None and any("A > the driver's 4 A" in why for why in c.within_driver)


# -- the region record, for any region -------------------------------------------------------------------------
REGIONS = st.integers(min_value=1, max_value=8).flatmap(lambda n: st.tuples(
    st.lists(st.floats(-5, 5), min_size=n, max_size=n), st.lists(st.floats(0, 5), min_size=n, max_size=n),
    st.floats(0.1, 1.0))).map(lambda t: CatchRegion(
        thetas=tuple(0.05 * k for k in range(len(t[0]))), lo=tuple(t[0]),
        hi=tuple(a + w for a, w in zip(t[0], t[1])), margin=t[2]))


@settings(max_examples=200, deadline=None)
@given(REGIONS, st.floats(-0.5, 0.5), st.floats(-6, 6))
def test_any_region_is_symmetric_shrinks_with_its_margin_and_survives_its_report(c: CatchRegion, th: float, w: float):
    assert c.recovered(th, w) == c.recovered(-th, -w)
    assert c.inside(th, w) == c.recovered(th / c.margin, w / c.margin)
    assert region_from_report(json.loads(json.dumps(region_report(c)))) == c


@pytest.mark.parametrize("change, words", [
    ({"theta_rad": [0.1, 0.2]}, "ascend from 0"), ({"margin": 0.0}, "margin"), ({"theta_dot_lo_rad_s": [0.0]}, "one"),
    ({"margin": "wide"}, "catch region")])
def test_a_malformed_region_is_refused(change: dict, words: str):
    rep = {**region_report(CatchRegion((0.0, 0.1), (-1.0, -1.0), (1.0, 0.5))), **change}
    with pytest.raises(ValueError, match=words):
        region_from_report(rep)
