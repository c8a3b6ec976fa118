"""hil check against the simulated rig on a bus: frames and rates, encoders, calibration, motor direction."""

from __future__ import annotations

import dataclasses
import math
import threading
import uuid

import pytest

from firmware_sim.rig import Rig, run_realtime
from hil import params
from hil.app.check import run_check
from hil.cli.check import check_options_from_args
from hil.cli.main import build_parser
from hil.timing import RealClock
from hil.transport import BusOptions, FrameIO, open_bus

P = params.load("default")


def check_against_rig(rig_params: params.RigParams, *extra: str, theta0: float = math.pi) -> dict:
    ch = f"check-{uuid.uuid4().hex}"
    clock = RealClock()
    io = FrameIO(open_bus(BusOptions.virtual(ch)), time_source=clock.now)
    rig = Rig(rig_params, io, theta0=theta0, t0=clock.now())
    stop = threading.Event()
    th = threading.Thread(target=run_realtime, args=(rig, clock), kwargs={"should_stop": stop.is_set}, daemon=True)
    th.start()
    try:
        args = build_parser().parse_args(["check", "-i", "virtual", "-c", ch, "--ignore-config", "--duration", "1",
                                          *extra])
        return run_check(P, check_options_from_args(args))
    finally:
        stop.set()
        th.join(2)
        io.shutdown()


@pytest.mark.realtime
def test_a_healthy_rig_passes_and_the_motor_moves_the_cart_to_plus_x():
    r = check_against_rig(P, "--motor-test")
    # the simulated rig pauses through stalls of this VM, so a rate may come out low; nothing else may fail
    assert all("Hz, expected" in problem for problem in r["problems"]), r["problems"]
    enc = r["messages"]["EncoderSample"]
    assert enc["rate_hz"] == pytest.approx(1000, rel=0.5) and enc["age_of_last_ms"] < 50
    assert r["heartbeats"] == {"encoder": "active", "driver": "idle"}
    assert r["motor_test"]["verdict"] == "ok" and r["motor_test"]["moved_m"] > 1e-3
    # hanging at rest: the hint is the offset that reads pi there (0 here: the simulated rig is calibrated)
    hint = r["encoders"]["calibration_hint"]
    assert hint["pendulum_at_rest"] and abs(hint["pend_offset_rad_if_hanging_now"]) < 2e-3


@pytest.mark.realtime
def test_a_cart_encoder_counting_backwards_is_reported():
    backwards = dataclasses.replace(P, encoders=dataclasses.replace(P.encoders, cart_sign=-1))
    r = check_against_rig(backwards, "--motor-test")
    assert not r["ok"] and "reversed" in r["motor_test"]["verdict"]


@pytest.mark.realtime
def test_no_rig_on_the_bus_is_a_clear_problem():
    ch = f"check-{uuid.uuid4().hex}"
    args = build_parser().parse_args(["check", "-i", "virtual", "-c", ch, "--ignore-config", "--duration", "0.3"])
    r = run_check(P, check_options_from_args(args))
    assert not r["ok"] and "no EncoderSample frames" in r["problems"]
