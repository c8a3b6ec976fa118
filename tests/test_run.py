"""``hil run`` against the simulated rig on a bus (python-can virtual, rig in a thread): balance, stale stop."""

from __future__ import annotations

import json
import os
import select
import signal
import subprocess
import sys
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
from .test_inputs import REPO, _env

P = params.load("default")


def start_rig(channel: str, stop: threading.Event, *, delay: float = 0.5, lifetime: float | None = None):
    """The rig in a thread, powered up ``delay`` s from now at 0.1 rad, held there (``hold="start"``, as a lab
    holds the pendulum) until the controller enables the driver: a controller that started after the rig,
    on a loaded machine, still catches from 0.1 rad, not from wherever the pendulum had fallen to."""
    clock = RealClock()
    io = FrameIO(open_bus(BusOptions.virtual(channel)), time_source=clock.now)
    holder: list[Rig] = []

    def power_up() -> None:
        if stop.wait(delay):
            return
        rig = Rig(P, io, theta0=0.1, t0=clock.now(), hold="start")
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


# -- hil run as a user runs it, with no rig on the bus: what it says (subprocesses; no timing asserted) --

def _hil(*argv: str) -> list[str]:
    return [sys.executable, "-m", "hil.cli", *argv]


NO_RIG = ("run", "-i", "virtual", "-c", "no-rig-here", "--ignore-config", "--rate", "200", "--no-tuning")


_TERMINALS: list[int] = []  # the pseudo-terminals' master ends, open until the test's process is done


@pytest.fixture(autouse=True)
def _close_terminals():
    yield
    while _TERMINALS:
        os.close(_TERMINALS.pop())


def _on_a_terminal(argv: list[str], *, until: str | None = None, timeout: float = 60) -> tuple[subprocess.Popen, str]:
    """Start ``argv`` with stderr on a pseudo-terminal; read it until ``until`` appears (or the process
    ends); returns the process and what stderr said. The terminal stays open until the test ends (closing
    it under a running process is a hang-up: its next line to stderr fails)."""
    master, slave = os.openpty()
    _TERMINALS.append(master)
    p = subprocess.Popen(argv, stdout=subprocess.PIPE, stderr=slave, text=True, cwd=REPO, env=_env())
    os.close(slave)
    said = ""
    end = time.monotonic() + timeout
    while time.monotonic() < end and (until is None or until not in said):
        ready, _, _ = select.select([master], [], [], 0.5)
        if ready:
            try:
                chunk = os.read(master, 4096).decode(errors="replace")
            except OSError:  # the process ended: the terminal is gone
                break
            if not chunk:
                break
            said += chunk
        elif p.poll() is not None:
            break
    return p, said


def test_hil_run_with_no_rig_says_no_frames_and_leaves_the_angle_fields_empty():
    res = subprocess.run(_hil(*NO_RIG, "--duration", "1", "--json"), capture_output=True, text=True, timeout=60,
                         cwd=REPO, env=_env())
    assert res.returncode == 1, res.stderr
    s = json.loads(res.stdout)
    assert s["outcome"].startswith("no frames from the rig: no EncoderSample on virtual/no-rig-here")
    assert s["final_theta_rad"] is None and s["final_x_m"] is None and s["max_abs_theta_rad"] is None
    assert s["settle_time_s"] is None and not s["balanced"]
    text = subprocess.run(_hil(*NO_RIG, "--duration", "0.5"), capture_output=True, text=True, timeout=60,
                          cwd=REPO, env=_env()).stdout
    lines = dict(line.split(None, 1) for line in text.splitlines())
    assert lines["final_theta_rad"] == "-" and lines["outcome"].startswith("no frames from the rig")
    assert set(lines) >= {"balanced", "final_mode", "reason", "max_abs_voltage_v", "cycles", "deadline_misses",
                          "skipped_cycles", "frames", "compute_us"}


def test_hil_run_waits_for_the_rig_visibly_on_a_terminal_and_an_interrupt_says_so():
    line = "waiting for the rig on virtual/no-rig-here (no EncoderSample yet)..."
    p, said = _on_a_terminal(_hil(*NO_RIG), until=line)
    assert line in said
    p.send_signal(signal.SIGINT)
    out, _ = p.communicate(timeout=30)
    assert p.returncode == 0, out  # the summary says why it was not a clean stop
    lines = dict(row.split(None, 1) for row in out.splitlines())
    assert lines["reason"] == "SIGINT" and lines["interrupted_by"] == "SIGINT"
    assert lines["outcome"].startswith("interrupted by SIGINT after ")


def test_a_terminal_that_goes_away_ends_the_waiting_lines_not_the_run():
    """The user's terminal closes (an ssh session drops) while hil run waits: its next status line fails
    with EIO, and the run carries on; SIGINT then stops it as always (exit 0, the summary on stdout)."""
    line = "waiting for the rig on virtual/no-rig-here (no EncoderSample yet)..."
    p, said = _on_a_terminal(_hil(*NO_RIG), until=line)
    assert line in said
    os.close(_TERMINALS.pop())  # hang up: the next "still waiting" line (5 s after the first) cannot be written
    time.sleep(6.0)
    assert p.poll() is None, "hil run ended when its terminal went away"
    p.send_signal(signal.SIGINT)
    out, _ = p.communicate(timeout=30)
    assert p.returncode == 0, out
    assert dict(row.split(None, 1) for row in out.splitlines())["interrupted_by"] == "SIGINT"


def test_hil_run_waits_silently_with_quiet_or_when_stderr_is_no_terminal():
    p, said = _on_a_terminal(_hil(*NO_RIG, "--duration", "2", "--quiet"))
    assert p.wait(timeout=30) == 1 and "waiting" not in said
    res = subprocess.run(_hil(*NO_RIG, "--duration", "2"), capture_output=True, text=True, timeout=60, cwd=REPO,
                         env=_env())
    assert res.returncode == 1 and res.stderr == ""


def test_an_interrupted_sim_says_so_and_a_pendulum_out_of_reach_says_why_it_was_never_caught(tmp_path):
    tel = tmp_path / "tel.csv"
    p = subprocess.Popen(_hil("sim", "--lockstep", "--duration", "3600", "--json", "--telemetry", str(tel)),
                         stdout=subprocess.PIPE, stderr=subprocess.PIPE, text=True, cwd=REPO, env=_env())
    t0 = time.monotonic()  # wait for 3 simulated seconds in the streamed telemetry (the catch settles in 1.2 s)
    while time.monotonic() - t0 < 120 and not (tel.exists() and tel.read_text().count("\n") > 3000):
        time.sleep(0.2)
    p.send_signal(signal.SIGTERM)
    out, err = p.communicate(timeout=60)
    assert p.returncode == 0, err
    s = json.loads(out)
    assert s["reason"] == "SIGTERM" and s["outcome"].startswith("interrupted by SIGTERM after ")
    assert s["balanced"] and s["sim_seconds"] < 3600  # it had caught the pendulum
    res = subprocess.run(_hil("sim", "--lockstep", "--duration", "1", "--theta0", "0.5", "--json"),
                         capture_output=True, text=True, timeout=60, cwd=REPO, env=_env())
    s = json.loads(res.stdout)
    assert res.returncode == 1 and s["final_mode"] == "stopped"
    assert s["outcome"].startswith("never caught: |theta| never came inside the catch angle")
