"""The controller's state machine and control law on plain readings (no bus)."""

from __future__ import annotations

import math

import pytest

from hil import params
from hil.control.controller import Controller, Mode, Supervision
from hil.node.rig_io import Reading
from hil.protocol import DriverStatus, EncoderSample

from .conftest import cached_design

P = params.load("default")
SUP = Supervision.from_params(P)


def reading(t: float, theta: float, x: float = 0.0, counter: int = 0, **kw) -> Reading:
    return Reading(sample=EncoderSample(0, 0, counter % 256), theta=theta, x=x, sample_time=t, last_sample_time=t,
                   samples_new=1, **kw)


def controller(dwell: float | None = 0.0, **supervision: object) -> Controller:
    """A controller; by default it catches at the first sample in the catch region (no dwell).
    ``supervision``: other :class:`Supervision` fields to change."""
    import dataclasses

    sup = SUP if dwell is None else dataclasses.replace(SUP, catch_dwell=dwell)
    return Controller(cached_design("default"), dataclasses.replace(sup, **supervision))


def test_idle_until_data_then_armed_then_balancing_within_the_catch_angle():
    c = controller(dwell=None)
    cmd = c.update(0.0, 0.001, Reading())
    assert c.mode == Mode.IDLE and (cmd.voltage, cmd.enable) == (0.0, False)
    c.update(0.001, 0.001, reading(0.001, 0.5))
    assert c.mode == Mode.ARMED  # 0.5 rad is outside the 0.3 rad catch angle
    for k in range(2, 10):
        cmd = c.update(k * 0.001, 0.001, reading(k * 0.001, 0.5, counter=k))
    assert c.mode == Mode.ARMED and not cmd.enable
    for k in range(10, 50):  # swinging in at 10 rad/s: still outside the catch angle until 0.3 rad
        cmd = c.update(k * 0.001, 0.001, reading(k * 0.001, 0.5 - 0.01 * (k - 9), counter=k))
    assert c.mode == Mode.ARMED and not cmd.enable
    entered = next(k for k in range(10, 50) if 0.5 - 0.01 * (k - 9) < 0.3)
    for k in range(50, 70):  # inside the catch angle: the filter gets catch_dwell (20 ms) to converge
        cmd = c.update(k * 0.001, 0.001, reading(k * 0.001, 0.1, counter=k))
    assert c.mode == Mode.BALANCING and cmd.enable
    assert c.balance_start == pytest.approx((entered + 20) * 0.001)


def test_control_law_is_minus_k_x_hat_clamped_to_the_driver_limit():
    c = controller()
    c.update(0.0, 0.001, reading(0.0, 0.01))
    c.update(0.001, 0.001, reading(0.001, 0.01, counter=1))
    assert c.mode == Mode.BALANCING
    x = c.estimator.state
    expected = -sum(k * v for k, v in zip(c.k, x))
    assert c.control().voltage == pytest.approx(max(-SUP.v_limit, min(SUP.v_limit, expected)))
    c.estimator.state = (0.25, 0.0, 0.0, 0.0)
    assert abs(c.control().voltage) == SUP.v_limit


@pytest.mark.parametrize(
    ("theta", "x", "reason"),
    [(0.7, 0.0, "angle limit"), (0.0, 0.35, "cart limit")],
)
def test_limits_end_in_a_safe_stop(theta, x, reason):
    c = controller()
    c.update(0.0, 0.001, reading(0.0, 0.0))
    c.update(0.001, 0.001, reading(0.001, 0.0, counter=1))
    steps = 200  # a physically plausible approach to the limit (1.4 m/s, 3.5 rad/s at most)
    for k in range(1, steps + 1):
        t = 0.001 + k * 0.001
        cmd = c.update(t, 0.001, reading(t, theta * k / steps, x * k / steps, counter=k + 1))
        if c.mode == Mode.FAULT:
            break
    assert c.mode == Mode.FAULT and reason in c.reason
    assert (cmd.voltage, cmd.enable) == (0.0, False)


def test_an_implausible_jump_is_rejected_as_a_lost_sample():
    c = controller(innovation_gate=math.inf)  # the physics bound alone (the innovation gate would catch it first)
    c.update(0.0, 0.001, reading(0.0, 0.0))
    c.update(0.001, 0.001, reading(0.001, 0.0, counter=1))
    updates = c.estimator.updates
    c.update(0.002, 0.001, reading(0.002, 0.4, counter=2))  # 0.4 rad in 1 ms: a glitch, not physics
    assert (c.gate.rejected, c.gated) == (1, 0)
    assert c.estimator.updates == updates and c.mode == Mode.BALANCING
    c.update(0.003, 0.001, reading(0.003, 0.001, counter=3))
    assert c.estimator.updates == updates + 1


def test_stale_data_is_a_fault_after_the_stale_time_and_enough_cycles():
    c = controller()
    c.update(0.0, 0.001, reading(0.0, 0.0))
    c.update(0.001, 0.001, reading(0.001, 0.0, counter=1))
    last = Reading(last_sample_time=0.001)
    c.update(0.05, 0.001, last)  # one late cycle (our own stall): not yet
    assert c.mode == Mode.BALANCING
    for k in range(5):
        c.update(0.051 + k * 0.001, 0.001, last)
    assert c.mode == Mode.FAULT and "stale" in c.reason


def test_a_lost_sample_is_a_predict_only_step():
    c = controller()
    c.update(0.0, 0.001, reading(0.0, 0.05))
    before = c.estimator.updates
    c.update(0.001, 0.001, Reading(last_sample_time=0.0))
    assert c.estimator.updates == before and c.estimator.predict_only == 1
    assert c.mode != Mode.FAULT


def test_driver_fault_and_foreign_commands_stop_the_controller():
    status = DriverStatus(0.0, 0.0, False, False, True, False, False, False, 0, 0)
    c = controller()
    c.update(0.0, 0.001, reading(0.0, 0.0))
    c.update(0.001, 0.001, reading(0.001, 0.0, counter=1))
    c.update(0.002, 0.001, reading(0.002, 0.0, counter=2, status=status, status_time=0.002))
    assert c.mode == Mode.FAULT and "driver" in c.reason
    c2 = controller()
    c2.update(0.0, 0.001, reading(0.0, 0.0, foreign_commands=2))
    assert c2.mode == Mode.FAULT and "foreign" in c2.reason


def test_stop_is_not_a_fault_and_sends_zero():
    c = controller()
    c.update(0.0, 0.001, reading(0.0, 0.0))
    c.stop("end of run")
    cmd = c.update(0.001, 0.001, reading(0.001, 0.0, counter=1))
    assert c.mode == Mode.STOPPED and (cmd.voltage, cmd.enable) == (0.0, False)


def test_a_non_voltage_design_is_refused():
    with pytest.raises(ValueError, match="voltage-input"):
        Controller(cached_design("default", kind="force"), SUP)


def test_angle_wrapping_catches_a_pendulum_that_turned_over():
    from hil.node.rig_io import wrap_angle

    assert wrap_angle(2 * math.pi + 0.1) == pytest.approx(0.1)
    assert wrap_angle(math.pi) == pytest.approx(-math.pi)  # [-pi, pi)
