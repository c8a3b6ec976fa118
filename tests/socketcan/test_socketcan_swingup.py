"""Swing-up from hanging over a real SocketCAN bus (issue 10): the two processes, a SIGINT mid-swing, a
new controller that swings the pendulum up and balances it.

The *swing-up* scenario (``socketcan_harness.run_swing_up``): ``firmware-sim --start hanging`` and ``hil run
--swing-up`` on the suite's slow rig (vm_rig.py). SWING_UP is ACTIVE on the heartbeat (the DBC's NodeState
table has no swing state), so what a bus observer sees of a swing is the driver enabled and driven while the
samples have the pendulum far from upright. Each process's frames are told apart by time.
"""

from __future__ import annotations

import math

import pytest
from socketcan_harness import (
    SWING_FAR_RAD,
    SWING_UP_TIMEOUT_S,
    SWING_VOLTS_V,
    UPRIGHT_HOLD_S,
    UPRIGHT_RAD,
    LoopRun,
    completed,
    first_driven_command,
    pendulum_angle,
    stop_command_after,
)

from hil.protocol import NodeState

pytestmark = pytest.mark.socketcan


@pytest.fixture
def swing_up(loop_runs: dict) -> LoopRun:
    """The swing-up scenario, or a failure naming the step that did not happen."""
    return completed(loop_runs["swing-up"])



def test_the_controller_drives_the_hanging_pendulum_with_the_motor_enabled(swing_up: LoopRun) -> None:
    """Before the SIGINT: enabled commands of several volts from the controller, the driver applying them,
    the controller's heartbeat ACTIVE, and the pendulum's samples far from upright (swinging, not balancing)."""
    ev = swing_up.events
    t0, t1 = ev["rig_started"], ev["sigint"]
    driven = [rec for _, rec in swing_up.decoded_between("MotorCommand", t0, t1) if rec.enable]
    assert driven and max(abs(rec.voltage) for rec in driven) > 2 * SWING_VOLTS_V
    status = [rec for _, rec in swing_up.decoded_between("DriverStatus", ev["swinging"] - 0.1, t1)]
    assert any(s.enabled and abs(s.applied_voltage) > SWING_VOLTS_V for s in status)
    states = {rec.state for _, rec in swing_up.decoded_between("HeartbeatHil", ev["swinging"], t1)}
    assert NodeState.ACTIVE in states
    angles = [abs(pendulum_angle(rec)) for _, rec in swing_up.decoded_between("EncoderSample", t0, t1)]
    assert min(angles) > SWING_FAR_RAD  # never near upright: it was stopped mid-swing


def test_sigint_mid_swing_puts_0_v_and_enable_0_on_the_bus_and_exits_0(swing_up: LoopRun) -> None:
    ev = swing_up.events
    off = stop_command_after(swing_up, ev["sigint"])
    assert off is not None and off.t < ev["hil_exited"] + 0.1, "no 0 V, Enable=0 command after the SIGINT"
    assert swing_up.hil_rc == 0, swing_up.hil_stderr[-2000:]
    # nothing drives the motor again until the new controller is started
    later = [rec for _, rec in swing_up.decoded_between("MotorCommand", off.t, ev["hil2_started"]) if rec.enable]
    assert not later
    status = [rec for _, rec in swing_up.decoded_between("DriverStatus", off.t + 0.5, ev["hil2_started"])]
    assert status and not any(s.enabled for s in status)


def test_a_new_controller_swings_the_pendulum_up_and_balances_it(swing_up: LoopRun) -> None:
    """The new ``hil run --swing-up`` takes over the rig the stopped one left (the pendulum swinging, the
    driver disabled), swings it up and balances: ACTIVE heartbeats, the driver enabled, the samples within
    UPRIGHT_RAD of upright for UPRIGHT_HOLD_S, within SWING_UP_TIMEOUT_S of its start."""
    ev = swing_up.events
    driven = first_driven_command(swing_up, ev["hil2_started"])
    assert driven is not None
    assert ev["balanced"] - ev["hil2_started"] < SWING_UP_TIMEOUT_S
    t0, t1 = ev["balanced"], ev["balanced"] + UPRIGHT_HOLD_S
    angles = [abs(pendulum_angle(rec)) for _, rec in swing_up.decoded_between("EncoderSample", t0, t1)]
    assert len(angles) > UPRIGHT_HOLD_S * 10 and max(angles) < UPRIGHT_RAD
    assert math.degrees(UPRIGHT_RAD) < 5  # "within a few degrees"
    status = [rec for _, rec in swing_up.decoded_between("DriverStatus", t0, t1)]
    assert status and all(s.enabled and not s.watchdog_tripped and not s.fault_latched for s in status)
    states = {rec.state for _, rec in swing_up.decoded_between("HeartbeatHil", t0, t1)}
    assert states == {NodeState.ACTIVE}
