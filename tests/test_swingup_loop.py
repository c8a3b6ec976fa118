"""Swing-up from hanging in the closed loop (issue 10): lock-step runs of rig and controller.

The energy law's physics is specified in tests/test_swingup.py; here the controller's SWING_UP mode,
its hand-over to balancing, its limits and its stop are specified on whole runs (docs/swing-up.md).
"""

from __future__ import annotations

import math

import numpy as np
import pytest

from hil import params as params_mod
from hil.app.sim import SimConfig, SimResult, run_sim
from hil.control.angles import wrap_angle
from hil.control.controller import Mode
from hil.control.design import make_design
from hil.errors import ParamsError
from hil.node.control_node import _NODE_STATE
from hil.protocol import NodeState

from .conftest import vm_rig

HANGING = math.pi + 1e-3  # at rest downwards, a milliradian off


def swing(name: str = "default", sets: tuple[str, ...] = (), *, duration: float = 10.0,
          rig_set: tuple[str, ...] = (), theta0: float = HANGING, **kw: object) -> SimResult:
    """A lock-step run with swing-up on, from ``theta0`` (hanging)."""
    p = params_mod.load(name, list(sets))
    rig = params_mod.rig_override(p, list(rig_set)) if rig_set else None
    return run_sim(p, make_design(p, kind="voltage"),
                   SimConfig(duration=duration, theta0=theta0, swing_up=True, rig_params=rig, **kw))  # type: ignore[arg-type]


def test_the_default_rig_swings_up_and_balances_within_five_seconds_inside_its_limits() -> None:
    r = swing(duration=8.0)
    s, su = r.summary, r.summary["swing_up"]
    assert s["balanced"], s["reason"]
    assert su["start_s"] < 0.1 and su["swing_up_time_s"] < 5.0
    assert [a["outcome"] for a in su["attempts"]] == ["balancing"]
    assert s["max_abs_x_m"] < 0.3 and su["peak_abs_x_m"] < 0.25
    assert s["max_abs_voltage_v"] <= s["voltage_limit_v"] + 1e-9
    tel = r.node.telemetry.array()
    t = tel["t"] - tel["t"][0]
    after = t >= su["balance_start_s"] + 2.0
    assert after.any()
    assert np.max(np.abs([wrap_angle(v) for v in tel["theta_true"][after]])) < math.radians(0.5)
    swinging = tel["mode"] == int(Mode.SWING_UP)
    assert np.max(np.abs(tel["voltage"][swinging])) <= params_mod.preset("default").limits.swing_voltage + 1e-9


@pytest.mark.parametrize(("name", "bound"), [("seed-001", 6.0), ("quanser-ip02", 9.0)])
def test_every_preset_swings_up_and_balances(name: str, bound: float) -> None:
    """seed-001, and the IP02 with its dry friction, pivot damping and 4 A current limit."""
    r = swing(name, duration=bound + 2.0)
    s = r.summary
    assert s["balanced"], s["reason"]
    assert s["swing_up"]["swing_up_time_s"] < bound
    assert s["end_stop_impacts"] == 0 and s["max_abs_x_m"] < params_mod.preset(name).limits.x_max


@pytest.mark.parametrize("sign", [1.0, -1.0])
def test_a_rig_ten_percent_off_the_design_in_both_masses_and_length_still_swings_up(sign: float) -> None:
    cp = params_mod.preset("default").cartpole
    f = 1.0 + 0.1 * sign
    r = swing(duration=10.0, rig_set=(f"cartpole.m={cp.m * f}", f"cartpole.l={cp.l * f}", f"cartpole.M={cp.M * f}"))
    assert r.summary["balanced"], r.summary["reason"]
    assert r.summary["swing_up"]["swing_up_time_s"] < 8.0


def vm_rig_swing(perturbation: float, *, catch_region: bool, sets: tuple[str, ...] = (),
                 duration: float = 30.0) -> SimResult:
    """The SocketCAN suite's slow rig (tests/socketcan/vm_rig.py: 25 Hz, a 0.8 m pendulum on 0.35 m of
    track), lock-step from hanging, with the design ``hil design`` freezes for it (its catch region) or
    without one."""
    from hil.app.catch_region import with_catch_region

    rig = vm_rig()
    p = params_mod.load("default", [*rig.OVERRIDES, *sets])
    d = make_design(p, kind="voltage", rate=rig.RATE_HZ)
    if catch_region:
        d = with_catch_region(p, d)
    return run_sim(p, d, SimConfig(duration=duration, theta0=math.pi + perturbation, rate=rig.RATE_HZ,
                                   swing_up=True))


@pytest.mark.parametrize(("perturbation", "catch_region"), [(1e-3, True), (-0.02, False), (0.05, True)])
def test_the_socketcan_suites_slow_rig_swings_up_at_25_hz_and_balances(perturbation: float,
                                                                       catch_region: bool) -> None:
    """A long pendulum's slow swing: the pumping is held to what the track takes (omega^2 x_guard), the
    guard brakes two periods early, and a pass over the top too fast to catch lowers the target."""
    r = vm_rig_swing(perturbation, catch_region=catch_region)
    s, su = r.summary, r.summary["swing_up"]
    assert s["balanced"], s["reason"]
    assert su["swing_up_time_s"] < 25.0
    assert su["misses"] >= 1  # the first pass over the top came too fast to catch, and the target came down
    assert s["end_stop_impacts"] == 0 and s["max_abs_x_m"] < 0.35
    assert s["max_abs_voltage_v"] <= s["voltage_limit_v"] + 1e-9


def test_a_swing_of_seconds_that_runs_out_of_time_ends_in_the_safe_stop() -> None:
    """15 s of gentle pumping at 25 Hz: the balance filter is not run through the swing (predicting the
    upright model for seconds once made its next update singular: an exception, not a safe stop)."""
    r = vm_rig_swing(1e-3, catch_region=False, sets=("swingup.a_max=0.5", "limits.swing_time=15"), duration=17.0)
    assert_safe_stop(r, "swing-up time limit")


def assert_safe_stop(r: SimResult, reason: str) -> None:
    """Ended in FAULT naming ``reason``, the driver disabled and at 0 V."""
    assert r.node.ctl.mode == Mode.FAULT
    assert reason in r.node.ctl.reason
    assert not r.rig.driver.enabled and r.rig.driver.voltage_cmd == 0.0
    assert r.summary["swing_up"]["balance_start_s"] is None or r.summary["final_mode"] == "fault"


def test_the_swing_time_limit_stops_the_motor() -> None:
    r = swing(sets=("limits.swing_time=1.0",), duration=3.0)
    assert_safe_stop(r, "swing-up time limit")
    assert 1.0 < r.summary["faults"][0]["t_s"] < 1.1


def test_the_swing_travel_limit_stops_the_motor() -> None:
    # an explicit a_max: the one derived from the track (omega^2 x_guard) would pump so gently inside a
    # 3 cm limit that the guard keeps the cart in
    r = swing(sets=("limits.swing_x_max=0.03", "swingup.a_max=3.8"), duration=3.0)
    assert_safe_stop(r, "swing-up travel limit")
    assert r.summary["max_abs_x_m"] < 0.05


def test_the_swing_energy_limit_stops_the_motor() -> None:
    # a_max above the drive's default pumps past E0 = 0.08 x 2 m g l; the limit sits just above E0
    r = swing(sets=("limits.swing_energy=0.09", "swingup.a_max=6.0"), duration=6.0)
    assert_safe_stop(r, "swing-up energy limit")


def test_a_failed_catch_goes_back_to_swing_up_and_the_last_attempt_ends_in_a_safe_stop() -> None:
    # a 0.03 rad angle limit: every catch falls out of it at once (in a 0.02 rad window the pendulum passes
    # through faster than the 20 ms a catch takes, however slow the target search makes it)
    r = swing(sets=("limits.theta_max=0.03", "limits.catch_angle=0.03", "swingup.attempts=2",
                    "limits.swing_energy=0.95"), duration=15.0)
    su = r.summary["swing_up"]
    assert [a["outcome"] for a in su["attempts"]] == ["fell", "fell"]
    assert len(su["starts_s"]) == 2 and su["starts_s"][1] > su["attempts"][0]["t_s"]
    assert_safe_stop(r, "2 catch attempts failed")


def test_a_stop_request_during_swing_up_leaves_the_motor_at_zero_volts_and_disabled() -> None:
    p = params_mod.preset("default")
    calls = 0

    def stop_at_one_second() -> bool:
        nonlocal calls
        calls += 1
        return calls > 1000

    r = run_sim(p, make_design(p, kind="voltage"), SimConfig(duration=10.0, theta0=HANGING, swing_up=True),
                should_stop=stop_at_one_second)
    tel = r.node.telemetry.array()
    assert tel["mode"][-1] == int(Mode.SWING_UP) and np.any(np.abs(tel["voltage"]) > 1.0)  # stopped mid-swing
    assert r.node.ctl.mode == Mode.STOPPED
    assert not r.rig.driver.enabled and r.rig.driver.voltage_cmd == 0.0
    assert r.summary["swing_up"]["balance_start_s"] is None and not r.summary["balanced"]


def test_without_swing_up_a_hanging_pendulum_is_never_driven() -> None:
    p = params_mod.preset("default")
    r = run_sim(p, make_design(p, kind="voltage"), SimConfig(duration=1.0, theta0=HANGING))
    tel = r.node.telemetry.array()
    assert np.all(tel["voltage"] == 0.0) and np.all(tel["mode"] <= int(Mode.ARMED))
    assert "swing_up" not in r.summary


def test_swinging_up_is_active_on_the_heartbeat() -> None:
    assert _NODE_STATE[Mode.SWING_UP] == NodeState.ACTIVE


@pytest.mark.parametrize(("key", "value"), [("limits.swing_voltage", "0"), ("limits.swing_x_max", "-0.1"),
                                            ("swingup.attempts", "0"), ("swingup.e0_margin", "0.6"),
                                            ("limits.swing_time", "0")])
def test_swing_up_parameters_outside_their_sense_are_refused_naming_the_key(key: str, value: str) -> None:
    with pytest.raises(ParamsError, match=key):
        params_mod.load("default", [f"{key}={value}"])


def test_a_max_defaults_from_what_the_swing_voltage_gives_the_resting_cart() -> None:
    p = params_mod.preset("quanser-ip02")
    cp, d = p.cartpole, p.drive
    at_rest = (p.limits.swing_voltage * d.force_per_volt - cp.breakaway) / (cp.M + d.reflected_mass + cp.m)
    assert params_mod.swing_a_max(p) == pytest.approx(p.swingup.a_margin * at_rest)
    assert params_mod.swing_a_max(params_mod.override(p, ["swingup.a_max=2.5"])) == 2.5


@pytest.mark.realtime
def test_hil_run_swing_up_stopped_mid_swing_leaves_0_v_and_disable_on_the_bus() -> None:
    """``hil run --swing-up`` against the hanging rig in a thread on a virtual bus; the stop request
    (what SIGINT sets) comes 1.5 s in, mid-swing."""
    import threading
    import time
    import uuid

    from firmware_sim.rig import Rig, run_realtime
    from hil.app.run import run_controller
    from hil.cli.main import build_parser
    from hil.cli.run import run_options_from_args
    from hil.timing import RealClock
    from hil.transport import BusOptions, FrameIO, open_bus

    p = params_mod.preset("default")
    ch = f"swing-{uuid.uuid4().hex}"
    stop = threading.Event()
    clock = RealClock()
    io = FrameIO(open_bus(BusOptions.virtual(ch)), time_source=clock.now)
    rig = Rig(p, io, theta0=HANGING, t0=clock.now())
    th = threading.Thread(target=run_realtime, args=(rig, clock), kwargs={"should_stop": stop.is_set}, daemon=True)
    th.start()
    args = build_parser().parse_args(["run", "-i", "virtual", "-c", ch, "--ignore-config", "--duration", "10",
                                      "--rate", "200", "--no-tuning", "--swing-up"])
    design = make_design(p, kind="voltage", rate=200.0)
    asked: list[float] = []

    def stop_after_one_and_a_half_seconds() -> bool:
        asked.append(time.monotonic())
        return asked[-1] - asked[0] > 1.5

    try:
        summary, node = run_controller(p, design, run_options_from_args(args),
                                       should_stop=stop_after_one_and_a_half_seconds)
        time.sleep(0.1)  # the rig takes the last frames
    finally:
        stop.set()
        th.join(2)
        io.shutdown()
    tel = node.telemetry.array()
    assert np.any(tel["mode"] == int(Mode.SWING_UP)) and np.any(np.abs(tel["voltage"]) > 1.0)
    assert node.ctl.mode == Mode.STOPPED and summary["final_mode"] == "stopped"
    assert rig.driver.output() == 0.0 and not rig.driver.enabled  # the last word on the bus was 0 V / disable
    su = summary["swing_up"]  # the run's summary carries the phases as hil sim's does
    assert su["start_s"] is not None and 0.0 <= su["start_s"] < 1.5
    assert su["balance_start_s"] is None and su["swing_up_time_s"] is None  # stopped mid-swing, never caught


def test_a_pendulum_hanging_perfectly_still_gets_a_first_push_and_swings_up() -> None:
    """Exactly at rest downwards every sample reads the same count and the observer's rate is exactly 0: the
    energy law's direction sign(theta_dot cos theta) is 0 there, so the law must start the swing itself (a
    real rig at rest, held by pivot friction, gives no motion to pump)."""
    p = params_mod.preset("default")
    r = run_sim(p, make_design(p, kind="voltage"), SimConfig(duration=10.0, theta0=math.pi, swing_up=True))
    assert r.summary["balanced"], r.summary["outcome"]
    assert r.summary["swing_up"]["swing_up_time_s"] < 5.0
