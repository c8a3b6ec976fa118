"""Safe states and recovery: the held pendulum, re-arming after stale data, bus-off and send failures."""

from __future__ import annotations

import can

from firmware_sim.faults import parse_fault
from hil import params
from hil.app.sim import SimConfig, run_sim
from hil.control.controller import Controller, Mode, Supervision
from hil.node.rig_io import Reading
from hil.protocol import EncoderSample
from hil.transport import describe_error_frame

from .conftest import cached_design

P = params.load("default")


def test_the_assistant_holds_the_pendulum_until_the_driver_is_enabled():
    res = run_sim(P, cached_design("default"), SimConfig(duration=3.0, theta0=0.2, hold="start"))
    assert res.summary["balanced"] and res.rig.releases == 1
    truth = res.node.telemetry.array()
    released_at = res.node.ctl.balance_start
    held = truth["t"] < released_at
    assert held.sum() > 10, "it was held for a while before the catch"
    assert (truth["theta_true"][held] == 0.2).all() and (truth["x_true"][held] == 0.0).all()


def test_after_the_rig_leaves_the_bus_the_controller_stops_and_with_recover_catches_again():
    fault = [parse_fault("bus-off:at=2,duration=0.3")]
    plain = run_sim(P, cached_design("default"), SimConfig(duration=5.0, faults=fault, hold="always"))
    assert plain.summary["final_mode"] == "fault" and "stale" in plain.summary["reason"]
    back = run_sim(P, cached_design("default"), SimConfig(duration=5.0, faults=fault, hold="always", recover=True))
    s = back.summary
    assert s["balanced"] and s["recoveries"] == 1
    assert len(s["faults"]) == 1 and "stale" in s["faults"][0]["reason"]
    assert back.rig.driver.trips == 1  # the rig's watchdog drove 0 V while the controller could not reach it


def test_latched_faults_do_not_recover():
    res = run_sim(P, cached_design("default"), SimConfig(duration=4.0, faults=[parse_fault("driver-fault:at=2")],
                                                         hold="always", recover=True))
    assert res.summary["final_mode"] == "fault" and "driver" in res.summary["reason"]
    assert res.summary["recoveries"] == 0


def balancing_controller() -> Controller:
    import dataclasses

    c = Controller(cached_design("default"), dataclasses.replace(Supervision.from_params(P), catch_dwell=0.0))
    for k in range(2):
        c.update(k * 0.001, 0.001, Reading(sample=EncoderSample(0, 0, k), sample_time=k * 0.001,
                                           last_sample_time=k * 0.001, samples_new=1))
    assert c.mode == Mode.BALANCING
    return c


def test_bus_off_stops_at_once_and_says_so():
    c = balancing_controller()
    c.update(0.002, 0.001, Reading(last_sample_time=0.001, bus_off=True, bus_errors=1,
                                   bus_error_text="bus-off"))
    assert c.mode == Mode.FAULT and "bus-off" in c.reason


def test_commands_that_cannot_be_sent_stop_the_controller():
    c = balancing_controller()
    c.update(0.002, 0.001, Reading(last_sample_time=0.001, tx_failures_in_row=3,
                                   tx_error_text="send 0x101: Failed to transmit: [Errno 100] Network is down"))
    assert c.mode == Mode.FAULT and "cannot send" in c.reason and "Network is down" in c.reason, c.reason


def test_error_frames_are_described_from_their_class_bits():
    passive = can.Message(arbitration_id=0x004, is_error_frame=True, data=bytes([0, 0x20, 0, 0, 0, 0, 0, 0]))
    assert describe_error_frame(passive) == ("controller problem, TX error-passive", False)
    off = can.Message(arbitration_id=0x040, is_error_frame=True, data=bytes(8))
    assert describe_error_frame(off) == ("bus-off", True)
    assert describe_error_frame(can.Message(arbitration_id=0x020, is_error_frame=True, data=bytes(8)))[0] == "no ACK"
