"""Restarting either process on a real SocketCAN bus while the other stays up (issue 3).

The *restarts* scenario (``socketcan_harness.run_restarts``): ``hil run --recover`` and ``firmware-sim
--hold always`` balance; the rig is stopped and a new rig process started; the controller is killed and a
new controller started. Each process's frames are told apart by time: the new process was started after
the old one had stopped.
"""

from __future__ import annotations

import itertools
import os

import pytest
from socketcan_harness import (
    COUNTER_BITS,
    IDS,
    RATE_HZ,
    RESTART_BALANCE_S,
    RIG_IDS,
    STALE_TIME_S,
    WATCHDOG_S,
    LoopRun,
    completed,
)

from hil import params as params_mod
from hil.node.rig_io import calibrate
from hil.protocol import NodeState

pytestmark = pytest.mark.socketcan
IN_VM = os.environ.get("PENDULUM_HIL_IN_VM") == "1"

P = params_mod.load("default")
VM_SLACK_S = 0.5  # the emulated VM pauses processes for 100-300 ms now and then
PERIOD_S = 1.0 / RATE_HZ


@pytest.fixture
def restarts(loop_runs: dict) -> LoopRun:
    """The restarts scenario, or a failure naming the step that did not happen."""
    return completed(loop_runs["restarts"])



def states_between(run: LoopRun, t0: float, t1: float) -> list[NodeState]:
    """The controller's heartbeat states with t0 < t < t1."""
    return [rec.state for _, rec in run.decoded_between("HeartbeatHil", t0, t1)]


def active_span(run: LoopRun, t0: float, t1: float) -> tuple[float, float]:
    """(first, last) ACTIVE heartbeat in (t0, t1), asserting nothing but ACTIVE in between."""
    hb = run.decoded_between("HeartbeatHil", t0, t1)
    active = [f.t for f, rec in hb if rec.state == NodeState.ACTIVE]
    assert active, "the controller never reported ACTIVE"
    others = [rec.state.name for f, rec in hb if active[0] <= f.t <= active[-1] and rec.state != NodeState.ACTIVE]
    assert not others, f"the controller left ACTIVE while balancing: {others[:5]}"
    return active[0], active[-1]


def assert_balanced(run: LoopRun, t0: float, t1: float) -> None:
    """From t0 to t1: the driver enabled and healthy, the pendulum near upright, the cart on the track."""
    status = [rec for _, rec in run.decoded_between("DriverStatus", t0 + 0.2, t1)]
    assert status and all(s.enabled and not s.watchdog_tripped and not s.fault_latched for s in status)
    samples = [calibrate(P.encoders, rec) for _, rec in run.decoded_between("EncoderSample", t0 + 1.0, t1)]
    assert samples, "no encoder samples while balancing"
    assert max(abs(th) for th, _ in samples) < 0.05
    assert max(abs(x) for _, x in samples) < 0.15


def test_the_controller_stops_when_the_rig_goes_and_catches_again_when_a_new_rig_comes(restarts: LoopRun) -> None:
    """Rig stopped: the controller (``--recover``) safe-stops on stale data and waits, commanding 0 V; a new
    rig process: it re-arms on the fresh samples, catches the held pendulum and balances again."""
    run, ev = restarts, restarts.events
    first_t0, first_t1 = active_span(run, 0.0, ev["stop_rig"])
    assert first_t1 - first_t0 >= RESTART_BALANCE_S - VM_SLACK_S
    last_old = max(f.t for f in run.frames_of("EncoderSample") if f.t < ev["rig2_started"])
    first_new = min(f.t for f in run.frames_of("EncoderSample") if f.t > ev["rig2_started"])
    waiting = (last_old + STALE_TIME_S + 2 * PERIOD_S + VM_SLACK_S, first_new)
    assert waiting[1] - waiting[0] > 1.0, "the rig stayed away for a while"
    states = states_between(run, *waiting)
    assert states and set(states) == {NodeState.FAULT}, "without encoder data the controller stays stopped"
    cmds = [rec for _, rec in run.decoded_between("MotorCommand", *waiting)]
    assert len(cmds) >= 3 and all(not c.enable and c.voltage == 0 for c in cmds), "and keeps commanding 0 V"
    t0, t1 = active_span(run, first_new, ev["kill_hil"])
    assert t0 - first_new < 10.0, f"caught again {t0 - first_new:.1f} s after the new rig's first sample"
    assert t1 - t0 >= RESTART_BALANCE_S - VM_SLACK_S
    assert_balanced(run, t0, t1)
    assert run.outputs["hil"]["rc"] == -9, "the controller stayed up until it was killed"
    rig1, rig2 = run.outputs["rig"], run.outputs["rig2"]
    assert rig1["rc"] == 0 and rig1["json"]["stopped_by"] == "SIGTERM"
    assert rig2["json"]["end_stop_impacts"] == 0


def test_a_new_controller_takes_over_after_the_old_one_was_killed(restarts: LoopRun) -> None:
    """Controller killed: the rig's watchdog trips (0 V) and its assistant holds the pendulum; a new
    controller re-arms the driver with its first commands, catches and balances."""
    run, ev = restarts, restarts.events
    old_cmds = [f for f in run.frames_of("MotorCommand") if f.t < ev["hil2_started"]]
    new_cmds = run.decoded_between("MotorCommand", ev["hil2_started"], float("inf"))
    last_old = old_cmds[-1].t
    assert last_old <= ev["kill_hil"] + VM_SLACK_S
    status = run.decoded_between("DriverStatus", last_old, float("inf"))
    trip_f = next(f for f, rec in status if rec.watchdog_tripped)
    assert WATCHDOG_S - 0.02 <= trip_f.t - last_old <= 10 * WATCHDOG_S
    first_new_cmd, first = new_cmds[0]
    assert (first.enable, first.voltage, first.counter) == (False, 0.0, 0), "the new controller starts disabled"
    tripped = [rec for f, rec in status if trip_f.t <= f.t < first_new_cmd.t]
    assert len(tripped) >= 10 and all(s.watchdog_tripped and not s.enabled and s.applied_voltage == 0
                                      for s in tripped), "0 V and WatchdogTripped until the new controller"
    rearmed = next(f.t for f, rec in status if f.t > first_new_cmd.t and not rec.watchdog_tripped)
    assert rearmed - first_new_cmd.t < 1.0, "its Enable=0 commands re-armed the driver"
    t0, t1 = active_span(run, first_new_cmd.t, ev["stop_hil2"] + VM_SLACK_S)
    assert t1 - t0 >= RESTART_BALANCE_S - VM_SLACK_S
    assert t1 >= ev["stop_hil2"] - VM_SLACK_S, "it balanced until it was stopped"
    assert_balanced(run, t0, t1)
    enabled = [rec.enable for f, rec in new_cmds if t0 + 0.1 < f.t < ev["stop_hil2"]]
    assert enabled and all(enabled), "every command while balancing enables the driver"
    rig2 = run.outputs["rig2"]["json"]
    assert rig2["driver"]["rejected"] == 0, "the trip reset the counter check: the new controller's counter is taken"
    assert rig2["hold_releases"] == 2, "the assistant let go for the old controller's catch and the new one's"


def test_the_interface_going_down_stops_the_controller_and_the_rig_cuts_the_motor(restarts: LoopRun) -> None:
    """``ip link set vcan2 down`` under the balancing new controller: its sends fail, it stops with the
    kernel's words and exits 1; the rig, which can neither hear nor speak, trips its watchdog to 0 V and
    says so on the wire once the interface is back up."""
    run, ev = restarts, restarts.events
    if "link_down" not in ev:
        if IN_VM or os.environ.get("CI") == "true":
            pytest.fail(f"the interface was not taken down: {run.notes}")
        pytest.skip("taking vcan down needs root: " + "; ".join(run.notes))
    hil2 = run.outputs["hil2"]
    report = hil2["json"]
    assert report is not None, f"no JSON from the new hil: {hil2['stdout'][-500:]!r}"
    assert hil2["rc"] == 1 and report["final_mode"] == "fault"
    assert report["reason"].startswith("cannot send on the bus"), report["reason"]
    assert "Network is down" in report["reason"], report["reason"]
    assert ev["hil2_exited"] - ev["link_down"] < 3 * PERIOD_S + 10 * VM_SLACK_S, "it stopped within a few cycles"
    assert not [f for f in run.loop_frames if ev["link_down"] < f.t < ev["link_up"]], "the bus was down"
    back = run.decoded_between("DriverStatus", ev["link_up"], float("inf"))
    assert back, "the rig spoke again once the interface was up"
    assert all(s.watchdog_tripped and not s.enabled and s.applied_voltage == 0 for _, s in back), \
        "0 V and WatchdogTripped: the motor was cut while nobody could reach the rig"
    rig2 = run.outputs["rig2"]["json"]
    assert rig2["driver"]["watchdog_trips"] == 2, "one trip for the killed controller, one for the lost bus"
    assert rig2["io"].get("tx_error", 0) > 0, "its own sends failed while the interface was down"
    assert not rig2["driver"]["enabled"]


def test_each_restart_shows_on_the_wire_as_that_process_counting_from_zero(restarts: LoopRun) -> None:
    """Within each process's life every counter steps by one; a restarted process's counters start at 0.

    (While the interface was down the rig's frames could not be sent, and its counters went on: they step
    by one on either side of that gap.)
    """
    run, ev = restarts, restarts.events
    down = (ev["link_down"], ev["link_up"]) if "link_down" in ev else None
    for kind, bits in COUNTER_BITS.items():
        restart = ev["rig2_started"] if IDS[kind] in RIG_IDS else ev["hil2_started"]
        counters = [(f.t, rec.counter) for f, rec in run.decoded(kind)]
        old = [c for t, c in counters if t < restart]
        new = [(t, c) for t, c in counters if t > restart]
        assert len(old) > 5 and len(new) > 5, kind
        assert new[0][1] == 0, f"{kind}: the new process's first counter is {new[0][1]}"
        lives = [old, [c for t, c in new if down is None or t < down[0]]]
        if down is not None:
            lives.append([c for t, c in new if t > down[1]])
        for life in lives:
            steps = {(b - a) % (1 << bits) for a, b in itertools.pairwise(life)}
            assert steps <= {1}, f"{kind}: counter steps {sorted(steps)}"
