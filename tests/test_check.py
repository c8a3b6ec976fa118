"""hil check against the simulated rig on a bus: frames and rates, encoders, calibration, motor direction."""

from __future__ import annotations

import dataclasses
import json
import math
import os
import select
import signal
import subprocess
import sys
import threading
import time
import uuid
from pathlib import Path

import pytest

from firmware_sim.plant import Plant
from firmware_sim.rig import Rig, run_realtime
from hil import params
from hil.app.check import hanging_swing_sign, pulse_cap, run_check
from hil.cli.check import check_options_from_args
from hil.cli.main import build_parser
from hil.timing import RealClock
from hil.transport import BusOptions, FrameIO, open_bus

P = params.load("default")


def check_against_rig(rig_params: params.RigParams, *extra: str, theta0: float = math.pi, x0: float = 0.0,
                      check_params: params.RigParams = P, rig_out: dict | None = None) -> dict:
    """``hil check`` (``check_params``) against a simulated rig (``rig_params``, hanging by default) on a virtual
    bus in real time; ``rig_out`` gets the rig's state after it: cart position [m], driver, end-stop impacts."""
    ch = f"check-{uuid.uuid4().hex}"
    clock = RealClock()
    io = FrameIO(open_bus(BusOptions.virtual(ch)), time_source=clock.now)
    rig = Rig(rig_params, io, theta0=theta0, x0=x0, t0=clock.now())
    stop = threading.Event()
    th = threading.Thread(target=run_realtime, args=(rig, clock), kwargs={"should_stop": stop.is_set}, daemon=True)
    th.start()
    try:
        args = build_parser().parse_args(["check", "-i", "virtual", "-c", ch, "--ignore-config", "--duration", "1",
                                          *extra])
        return run_check(check_params, check_options_from_args(args))
    finally:
        time.sleep(0.1)  # the rig takes the last frames
        stop.set()
        th.join(2)
        io.shutdown()
        if rig_out is not None:
            rig_out.update(x=rig.plant.s.x, enabled=rig.driver.enabled, trips=rig.driver.trips,
                           impacts=rig.plant.s.impacts)


@pytest.mark.realtime
def test_a_healthy_rig_passes_and_the_motor_moves_the_cart_to_plus_x():
    r = check_against_rig(P, "--motor-test")
    # the simulated rig pauses through stalls of this VM, so a rate may come out low; nothing else may fail
    assert all("Hz, expected" in problem for problem in r["problems"]), r["problems"]
    enc = r["messages"]["EncoderSample"]
    assert enc["rate_hz"] == pytest.approx(1000, rel=0.5) and enc["age_of_last_ms"] < 50
    assert r["heartbeats"] == {"encoder": "active", "driver": "idle"}
    assert r["motor_test"]["verdict"].startswith("ok") and r["motor_test"]["moved_m"] > 1e-3
    assert r["motor_test"]["pendulum"]["verdict"] == "ok"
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


# -- the motor test's caps, from the parameters, checked before a bus opens -----------------------------------------
@pytest.mark.parametrize("preset", ["default", "seed-001", "seed-000"])
@pytest.mark.parametrize("volts", [0.5, 5.0, 10.0])
def test_a_pulse_at_its_cap_leaves_the_cart_inside_the_soft_limit(preset: str, volts: float):
    p = params.load(preset)
    plant = Plant(p, theta0=math.pi)  # the nonlinear rig from rest, the pendulum hanging: pulse, then 0 V
    plant.advance(pulse_cap(p, volts), volts)
    for _ in range(300):
        plant.advance(0.01, 0.0)
    assert 0 < plant.s.x < p.limits.x_max and plant.s.impacts == 0


def test_the_cap_follows_the_drive_and_the_mass():
    heavier = params.override(P, [f"cartpole.M={P.cartpole.M * 4}"])
    assert pulse_cap(P, 10.0) < pulse_cap(P, 5.0) < pulse_cap(P, 1.0)
    assert pulse_cap(heavier, 5.0) > pulse_cap(P, 5.0)


@pytest.mark.parametrize(("extra", "words"), [
    (("--pulse", "1e9"), "exceeds the cap"),
    (("--pulse", "6", "--volts", "5"), "exceeds the cap"),
    (("--volts", "11"), "driver.v_limit = 10 V"),
])
def test_a_motor_test_beyond_its_caps_is_refused_before_the_bus_opens(extra: tuple[str, ...], words: str):
    # no rig, and a bus that would not open: the refusal comes first
    res = subprocess.run([sys.executable, "-m", "hil.cli.main", "check", "-i", "no-such-interface", "-c", "x",
                          "--ignore-config", "--motor-test", *extra], capture_output=True, text=True, cwd=REPO,
                         timeout=60)
    assert res.returncode == 2 and words in res.stderr and "Traceback" not in res.stderr
    assert len(res.stderr.strip().splitlines()) == 1


# -- the pendulum's sign, from the model, against the nonlinear rig -----------------------------------------------
def test_a_hanging_pendulum_swings_against_the_carts_push_as_the_model_says():
    plant = Plant(P, theta0=math.pi)
    plant.advance(0.05, 5.0)
    swing = math.remainder(plant.s.theta - math.pi, 2 * math.pi)
    assert plant.s.x > 0 and abs(swing) > 1e-3
    assert hanging_swing_sign(P.cartpole) == int(math.copysign(1, swing)) == 1


# -- the motor test against the simulated rig, real time -------------------------------------------------------
@pytest.mark.realtime
def test_a_pendulum_encoder_counting_backwards_is_reported():
    flipped = dataclasses.replace(P, encoders=dataclasses.replace(P.encoders, pend_sign=-1))
    r = check_against_rig(flipped, "--motor-test")
    assert not r["ok"] and "reversed" in r["motor_test"]["pendulum"]["verdict"]
    assert "pend_sign = -1" in r["motor_test"]["pendulum"]["verdict"]


@pytest.mark.realtime
def test_an_angle_offset_that_would_park_the_cart_off_centre_is_flagged():
    off = dataclasses.replace(P, encoders=dataclasses.replace(P.encoders, pend_offset_rad=0.01))
    r = check_against_rig(P, check_params=off)
    park = r["encoders"]["park_offset_m_if_hanging"]
    assert abs(park) > 0.05  # 10 mrad times K_theta / K_x (about 8 m/rad)
    assert any("park the cart" in problem for problem in r["problems"])


@pytest.mark.realtime
def test_the_pulse_stops_at_the_soft_limit():
    rig: dict = {}
    r = check_against_rig(P, "--motor-test", "--volts", "3", "--pulse", "0.25", x0=0.29, rig_out=rig)
    mt = r["motor_test"]
    assert mt["stopped"] == "soft limit" and "stopped at the soft limit" in mt["verdict"] and not r["ok"]
    assert P.limits.x_max <= mt["x_at_stop_m"] < P.limits.x_max + 0.03
    assert mt["pulse_run_s"] < 0.25
    assert rig["impacts"] == 0 and not rig["enabled"] and rig["trips"] == 0  # disabled by the check, not the watchdog


@pytest.mark.realtime
def test_the_pulse_stops_at_an_end_stop_flag():
    # a rig whose end stops (+-260 mm) are inside the soft limit its parameters give (the check's are P's)
    short = dataclasses.replace(P, track=dataclasses.replace(P.track, length=0.52))
    rig: dict = {}
    r = check_against_rig(short, "--motor-test", "--volts", "3", "--pulse", "0.25", x0=0.25, rig_out=rig)
    mt = r["motor_test"]
    assert mt["stopped"] == "end stop" and "end stop hit (+x)" in mt["verdict"] and not r["ok"]
    assert mt["pulse_run_s"] < 0.25 and not rig["enabled"] and rig["trips"] == 0


@pytest.mark.realtime
def test_no_pulse_from_outside_the_soft_limit():
    rig: dict = {}
    r = check_against_rig(P, "--motor-test", x0=0.32, rig_out=rig)
    assert r["motor_test"]["verdict"].startswith("refused") and not r["ok"]
    assert rig["x"] == pytest.approx(0.32, abs=1e-6)


# -- stop signals during the pulse: 0 V and disable on the bus, exit 0 --------------------------------------------
REPO = Path(__file__).resolve().parent.parent
# hil check in the main thread against the simulated rig in a thread on one virtual bus; "enabled" on stderr
# when the rig's driver first obeys an Enable=1 (the pulse has begun); the rig's driver state on stdout after
RIG_AND_CHECK = """
import json, math, sys, threading, time
from firmware_sim.rig import Rig, run_realtime
from hil import params
from hil.cli.main import main
from hil.timing import RealClock
from hil.transport import BusOptions, FrameIO, open_bus
p = params.load("default")
clock = RealClock()
io = FrameIO(open_bus(BusOptions.virtual("sig")), time_source=clock.now)
rig = Rig(p, io, theta0=math.pi, t0=clock.now())
stop = threading.Event()
threading.Thread(target=run_realtime, args=(rig, clock), kwargs={"should_stop": stop.is_set}, daemon=True).start()
def watch():
    while not rig.driver.enabled:
        time.sleep(0.001)
    print("enabled", file=sys.stderr, flush=True)
threading.Thread(target=watch, daemon=True).start()
code = main(["check", "-i", "virtual", "-c", "sig", "--ignore-config", "--duration", "0.5", "--motor-test",
             "--volts", "1", "--pulse", "0.5", "--json"])
time.sleep(0.1)
stop.set()
print(json.dumps({"enabled": rig.driver.enabled, "voltage": rig.driver.voltage_cmd, "trips": rig.driver.trips}))
sys.exit(code)
"""


@pytest.mark.realtime
@pytest.mark.parametrize("sig", [signal.SIGINT, signal.SIGTERM], ids=["SIGINT", "SIGTERM"])
def test_a_stop_signal_during_the_pulse_gives_0_volts_and_disable_and_exit_0(sig: signal.Signals):
    env = {**os.environ, "PYTHONPATH": str(REPO)}
    proc = subprocess.Popen([sys.executable, "-c", RIG_AND_CHECK], stdout=subprocess.PIPE, stderr=subprocess.PIPE,
                            text=True, cwd=REPO, env=env)
    try:
        ready, _, _ = select.select([proc.stderr], [], [], 60)
        assert ready and proc.stderr.readline().strip() == "enabled"
        proc.send_signal(sig)
        out, err = proc.communicate(timeout=30)
    finally:
        if proc.poll() is None:
            proc.kill()
            proc.communicate()
    assert proc.returncode == 0, err
    assert "Traceback" not in err
    report, driver = out.split("\n{")[0] + "", json.loads("{" + out.split("\n{")[-1])
    r = json.loads(report)
    assert r["partial"] and r["interrupted_by"] == sig.name and r["motor_test"]["stopped"] == "interrupted"
    assert r["motor_test"]["pulse_run_s"] < 0.5
    assert driver == {"enabled": False, "voltage": 0.0, "trips": 0}  # the check's own disable, not the watchdog
