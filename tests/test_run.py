"""``hil run`` against the simulated rig on a bus (python-can virtual, rig in a thread): balance, stale stop."""

from __future__ import annotations

import threading
import time
import uuid

import pytest

from firmware_sim.rig import Rig, run_realtime
from hil import params
from hil.app.run import run_controller
from hil.cli.main import build_parser
from hil.cli.run import run_options_from_args
from hil.timing import RealClock
from hil.transport import BusOptions, FrameIO, open_bus

from .conftest import cached_design

P = params.load("default")


def start_rig(channel: str, stop: threading.Event, *, delay: float = 0.5, lifetime: float | None = None):
    """The rig in a thread, powered up ``delay`` s from now (the controller is waiting by then) at 0.1 rad."""
    clock = RealClock()
    io = FrameIO(open_bus(BusOptions.virtual(channel)), time_source=clock.now)
    holder: list[Rig] = []

    def power_up() -> None:
        if stop.wait(delay):
            return
        rig = Rig(P, io, theta0=0.1, t0=clock.now())
        holder.append(rig)
        until = clock.now() + lifetime if lifetime is not None else None
        run_realtime(rig, clock, should_stop=stop.is_set, until=until)

    th = threading.Thread(target=power_up, daemon=True)
    th.start()
    return holder, io, th


@pytest.mark.realtime
def test_hil_run_balances_the_rig_on_a_bus_and_leaves_the_motor_off():
    ch = f"run-{uuid.uuid4().hex}"
    stop = threading.Event()
    holder, io, th = start_rig(ch, stop)
    # --no-tuning: the spin of the default tuning is for a controller alone on its core, not one sharing
    # the GIL with the rig's thread as here
    # 4 s: the rig powers up at 0.5 s and the catch from 0.1 rad settles within 0.5 deg about 1.2 s later
    # (with 2 s a loaded CI machine once ended the run still outside the band: stopped, not "balanced")
    args = build_parser().parse_args(["run", "-i", "virtual", "-c", ch, "--ignore-config", "--duration", "4",
                                      "--rate", "200", "--no-tuning"])
    try:
        summary, node = run_controller(P, cached_design("default", rate=200.0), run_options_from_args(args),
                                       should_stop=lambda: False)
        time.sleep(0.1)  # the rig takes the last frames
    finally:
        stop.set()
        th.join(2)
        io.shutdown()
    assert node.ctl.balance_start is not None
    assert 0 < summary["sample_age_us"]["p50"] < 5000  # the frame's bus stamp is before its use, by < 1 period
    assert summary["frames"]["received"]["EncoderSample"] >= summary["cycles"] // 2
    assert summary["frames"]["sent"]["MotorCommand"] == summary["cycles"] + 3  # one a cycle, then the safe stop
    refused = summary["frames"]["samples_refused"]
    assert refused == {"innovation_gate": node.ctl.gated, "implausible": node.ctl.gate.rejected}
    assert sum(refused.values()) <= summary["frames"]["received"]["EncoderSample"]
    if summary["final_mode"] == "stopped":  # unless a VM stall starved it, it ran to the end balanced
        assert summary["balanced"] and abs(summary["final_theta_rad"]) < 0.05, \
            {k: summary[k] for k in ("final_theta_rad", "final_x_m", "deadline_misses", "faults")}
    else:
        assert "stale" in summary["reason"] or "watchdog" in summary["reason"]
    rig = holder[0]
    assert rig.driver.output() == 0.0 and not rig.driver.enabled  # the last word was 0 V / disable


@pytest.mark.realtime
def test_hil_run_stops_on_stale_encoder_data_when_the_rig_goes_away():
    ch = f"run-{uuid.uuid4().hex}"
    stop = threading.Event()
    _, io, th = start_rig(ch, stop, lifetime=0.8)  # the rig dies after 0.8 s
    args = build_parser().parse_args(["run", "-i", "virtual", "-c", ch, "--ignore-config", "--duration", "5",
                                      "--rate", "200"])
    try:
        summary, node = run_controller(P, cached_design("default", rate=200.0), run_options_from_args(args),
                                       should_stop=lambda: False)
    finally:
        stop.set()
        th.join(2)
        io.shutdown()
    assert summary["final_mode"] == "fault" and "stale" in summary["reason"]
    assert not summary["balanced"]
    assert summary["wall_seconds"] < 4.0
    tel = node.telemetry.array()
    assert tel["voltage"][-1] == 0.0 and tel["enable"][-1] == 0.0
