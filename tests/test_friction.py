"""The controller on a rig with dry friction: it balances without a limit cycle or a false stuck-encoder fault,
and a frozen encoder is still found.

Lock-step runs of the default rig with the friction of issue 9: Coulomb friction at the cart (stiction 1.3 times
it), viscous and dry friction at the pivot (the IP02's Bp and a small dry torque) and a 4 A amplifier. The design
gets the same parameters (``--set`` changes both) and compensates with its disturbance observer, the default.
"""

from __future__ import annotations

import functools
import math
from typing import Any

import numpy as np
import pytest

from firmware_sim.faults import parse_fault
from hil import params
from hil.app.sim import SimConfig, run_sim
from hil.control.design import make_design

THETA_BAND = math.radians(0.5)  # the issue's +-0.5 deg [rad]
CART_PP = {0.5: 0.010, 1.0: 0.020}  # the cart peak-to-peak after settling [m], by Coulomb force [N]
FOUND_WITHIN_S = 0.150  # a frozen encoder is found within this [s]
# the command's sign changes per second: the ideal rig's own command reverses 12-18 times a second on quantisation;
# chatter on a quantised velocity would be a reversal every few cycles (hundreds a second)
MAX_REVERSALS_PER_S = 25.0


def friction_params(coulomb: float, mode: str = "observer") -> params.RigParams:
    """The default rig with the issue's friction and current limit, compensated by ``mode``."""
    return params.load("default", [
        f"cartpole.coulomb={coulomb}", f"cartpole.stiction={1.3 * coulomb}", "cartpole.pivot_damping=0.0024",
        "cartpole.pivot_coulomb=0.0005", "driver.current_limit=4", f"control.friction={mode}"])


@functools.cache
def long_run(coulomb: float, mode: str = "observer") -> dict[str, Any]:
    """The summary of 60 s of balance after a catch from 0.2 rad."""
    p = friction_params(coulomb, mode)
    return run_sim(p, make_design(p), SimConfig(duration=60.0, theta0=0.2)).summary


@pytest.mark.parametrize("coulomb", [0.5, 1.0])
def test_a_minute_of_balance_with_friction_has_no_fault_and_no_limit_cycle(coulomb: float):
    s = long_run(coulomb)
    assert s["faults"] == [] and s["balanced"], s["reason"]
    late = s["second_half"]
    assert late["max_abs_theta_rad"] < THETA_BAND
    assert late["cart_peak_to_peak_m"] <= CART_PP[coulomb]
    assert late["voltage_reversals_per_s"] < MAX_REVERSALS_PER_S
    # the observer brings the cart back towards the centre (without it: 30-51 mm off; with the timed bus 2.3 mm)
    assert abs(s["final_x_m"]) < 0.005


def test_the_feedforward_alternative_balances_too():
    s = long_run(0.5, "feedforward")
    assert s["faults"] == [] and s["balanced"], s["reason"]
    assert s["second_half"]["max_abs_theta_rad"] < THETA_BAND
    assert s["second_half"]["cart_peak_to_peak_m"] <= CART_PP[0.5]
    assert s["second_half"]["voltage_reversals_per_s"] < MAX_REVERSALS_PER_S


def test_a_design_that_knows_no_friction_balances_a_rig_that_has_it_without_a_false_fault():
    """The issue's first finding: dry friction added to the rig alone (the design, as on a real rig, has no figure
    for it) raised a false stuck fault. The disturbance observer allows for forces the design does not know, so a
    cart that friction holds still is not taken for a frozen encoder."""
    p = params.load("default")
    rig = params.rig_override(p, ["cartpole.coulomb=0.5", "cartpole.stiction=0.65", "cartpole.pivot_damping=0.0024",
                                  "cartpole.pivot_coulomb=0.0005", "driver.current_limit=4"])
    s = run_sim(p, make_design(p), SimConfig(duration=30.0, theta0=0.2, rig_params=rig)).summary
    assert s["faults"] == [] and s["balanced"], s["reason"]
    assert s["second_half"]["max_abs_theta_rad"] < THETA_BAND
    assert s["second_half"]["cart_peak_to_peak_m"] <= CART_PP[0.5]


def stuck_fault_after(p: params.RigParams, at: float) -> float | None:
    """Seconds from freezing the encoder at ``at`` [s] to the controller's stuck fault (None: never)."""
    res = run_sim(p, make_design(p), SimConfig(duration=at + 0.5, faults=[parse_fault(f"stuck-encoder:at={at}")]))
    stuck = [f["t_s"] for f in res.summary["faults"] if "stuck" in f["reason"]]
    return stuck[0] - at if stuck else None


@pytest.mark.parametrize("coulomb, at", [(0.0, 0.8), (0.5, 0.8), (1.0, 2.0)])
def test_an_encoder_frozen_while_the_rig_moves_is_found_within_150_ms(coulomb: float, at: float):
    """Frozen while the catch settles: the prediction runs away from the counts, or the cart is pushed harder
    than friction holds, long before the pendulum falls."""
    found = stuck_fault_after(friction_params(coulomb), at)
    assert found is not None and found <= FOUND_WITHIN_S


def test_on_a_frictionless_design_an_encoder_frozen_at_rest_is_found_too():
    """The ideal rig is never at rest upright: frozen counts with frozen innovations are a frozen encoder. At rest
    there is nothing to see for longer (the 100 ms blocks of the watch before this change took 321 ms from 3 s);
    the pendulum left alone needs about 0.96 s to reach the angle limit (tests/test_faults.py)."""
    for at in (3.5, 4.5):
        found = stuck_fault_after(params.load("default"), at)
        assert found is not None and found <= 0.35


@pytest.mark.parametrize("coulomb, at", [(0.5, 4.5), (1.0, 7.3)])
def test_an_encoder_frozen_at_rest_is_found_before_the_pendulum_has_gone_anywhere(coulomb: float, at: float):
    """At rest a frozen encoder looks like the rig at rest, until the command would have moved the cart: found
    then, while the real pendulum still leans less than 0.05 rad (the angle limit is 0.6)."""
    p = friction_params(coulomb)
    res = run_sim(p, make_design(p), SimConfig(duration=at + 1.0, faults=[parse_fault(f"stuck-encoder:at={at}")]))
    stuck = [f["t_s"] for f in res.summary["faults"] if "stuck" in f["reason"]]
    assert stuck and stuck[0] - at < 1.0
    tel = res.node.telemetry.array()
    t = tel["t"] - tel["t"][0]
    unseen = (t >= at) & (t <= stuck[0])
    assert np.max(np.abs(tel["theta_true"][unseen])) < 0.05
