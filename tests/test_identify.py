"""``hil identify``: safe experiments on a hidden simulated rig, a grey-box fit that recovers it, offline the same.

The simulated rig's parameters (TRUE) are never shown to the identifier: it sees frames through the codec
and ``RigInterface`` only, and starts from a deliberately wrong START (cart mass, friction, motor constant
and pendulum inertia all tens of percent off). m and l are START's, as on a real rig (weighed, balanced).
"""

from __future__ import annotations

import json
import math
import time
import uuid

import can
import pytest

from hil import params
from hil.cli.main import main
from hil.ident.experiments import Safety, plan
from hil.ident.fit import combinations
from hil.ident.record import read_traces
from hil.ident.session import run_lockstep, run_on_bus
from hil.transport import BusOptions

TRUE_TOML = """base = "default"
name = "hidden-rig"
[cartpole]
coulomb = 0.4
stiction = 0.6
pivot_damping = 0.0005
pivot_coulomb = 0.0005
"""
START_TOML = """base = "default"
name = "start-guess"
[cartpole]
M = 0.8
b = 2.0
J = 0.005
coulomb = 0.1
[drive]
Kt = 0.0095
Ke = 0.0095
"""


@pytest.fixture(scope="module")
def files(tmp_path_factory):
    d = tmp_path_factory.mktemp("identify")
    (d / "true.toml").write_text(TRUE_TOML)
    (d / "start.toml").write_text(START_TOML)
    return d


@pytest.fixture(scope="module")
def online(files):
    """One identification of the hidden rig, lock-step, with its trace and JSON summary."""
    import contextlib
    import io

    out = io.StringIO()
    with contextlib.redirect_stdout(out):
        code = main(["identify", "--sim-params", str(files / "true.toml"), "--params", str(files / "start.toml"),
                     "-o", str(files / "rig.toml"), "--trace", str(files / "ident.log"), "--json", "--quiet"])
    return code, json.loads(out.getvalue())


def test_the_identified_rig_is_the_hidden_one_within_the_stated_tolerances(online, files):
    code, s = online
    assert code == 0
    err = s["recovery_error_pct"]
    start, true = combinations(params.load(str(files / "start.toml"))), combinations(params.load(str(files /
                                                                                                     "true.toml")))
    assert abs(start["M_total"] / true["M_total"] - 1) > 0.2  # START really was wrong
    assert abs(start["force_per_volt"] / true["force_per_volt"] - 1) > 0.2 and start["coulomb"] < 0.3 * true["coulomb"]
    for key in ("M_total", "force_per_volt", "b_total", "coulomb"):
        assert abs(err[key]) < 15.0, (key, err[key])
    assert abs(err["pendulum_frequency"]) < 2.0
    assert abs(err["L_eq"]) < 2.0
    # the motion itself fixes the ratios to the force per volt much tighter than the absolute scale
    r = s["ratios_per_fpv"]
    assert r["M_total/fpv"]["value"] == pytest.approx(true["M_total"] / true["force_per_volt"], rel=0.02)
    assert r["b_total/fpv"]["value"] == pytest.approx(true["b_total"] / true["force_per_volt"], rel=0.02)
    # the stiction above the Coulomb friction is found from the slow ramps
    assert s["identified"]["stiction_excess"]["value"] == pytest.approx(0.2 * (1 + err["force_per_volt"] / 100),
                                                                        rel=0.2)
    assert s["validation"]["windows"] >= 3 and s["validation"]["x_rms_m"] < 2e-3
    assert s["validation"]["theta_rms_rad"] < 0.02


def test_the_driver_current_fixes_the_cart_scale_the_motion_leaves_open(online, files):
    """Scaling every force and mass together moves the cart alike: the absolute scale comes from the
    armature current, i = (V - (Ke Kg / r) x_dot) / R, and Kt = Ke (SI units)."""
    _, s = online
    true = params.load(str(files / "true.toml"))
    d = true.drive
    assert s["scale_from"] == "current"
    m = s["motor_from_current"]
    assert m["R"] == pytest.approx(d.R, rel=0.01)
    assert m["emf_per_speed"] == pytest.approx(d.Ke * d.gear_ratio / d.pulley_radius, rel=0.01)
    for key in ("M_total", "force_per_volt", "b_total"):  # the pendulum's reaction alone left them 5.5 % off
        assert abs(s["recovery_error_pct"][key]) < 2.0, (key, s["recovery_error_pct"][key])
    assert abs(s["recovery_error_pct"]["coulomb"]) < 5.0
    p = params.load(str(files / "rig.toml"))
    assert abs(p.drive.R / d.R - 1) < 0.01
    assert p.cartpole.b == pytest.approx(true.cartpole.b, rel=0.1)


def test_a_record_without_the_current_leaves_the_scale_to_the_pendulum(online, files):
    from dataclasses import replace

    from hil.ident.fit import motor_from_current

    rec = read_traces([files / "ident.log"])
    start = params.load(str(files / "start.toml"))
    assert motor_from_current(rec, start) is not None
    assert motor_from_current(replace(rec, status_voltage=None), start) is None
    frozen = replace(rec, cart_count=rec.cart_count * 0 + rec.cart_count[0])  # a cart that never moved
    assert motor_from_current(frozen, start) is None


def test_the_output_file_is_a_parameter_file_with_confidence_intervals(online, files):
    text = (files / "rig.toml").read_text()
    assert text.count("+-") >= 8 and "not separable" in text
    p = params.load(str(files / "rig.toml"))
    true = params.load(str(files / "true.toml"))
    got, want = combinations(p), combinations(true)
    assert got["force_per_volt"] == pytest.approx(want["force_per_volt"], rel=0.15)
    assert p.encoders == true.encoders and p.cartpole.m == true.cartpole.m
    from hil.control.design import make_design

    assert make_design(p, kind="voltage", rate=1000.0) is not None  # hil design --params rig.toml takes it


def test_the_experiments_stayed_inside_their_limits(online):
    _, s = online
    e = s["experiments"]
    safety = Safety.from_params(params.load("default"))
    assert e["ended"] == "complete"
    assert e["max_abs_x_m"] <= safety.x_max and e["max_abs_voltage_v"] <= safety.v_max
    assert e["max_swing_rad"] <= safety.swing_max
    assert e["rig_seconds"] <= 60.0


def test_offline_on_the_recorded_trace_gives_the_same_result_as_online(online, files, capsys):
    _, s = online
    code = main(["identify", "--from", str(files / "ident.log"), "--params", str(files / "start.toml"), "--json",
                 "--compare", str(files / "true.toml")])
    assert code == 0
    off = json.loads(capsys.readouterr().out)
    for key, v in s["identified"].items():
        assert off["identified"][key]["value"] == pytest.approx(v["value"], rel=1e-9, abs=1e-12), key


def _hidden_rig() -> params.RigParams:
    return params.load("default", ["cartpole.coulomb=0.3"])


def test_a_breach_of_the_soft_travel_limit_ends_in_0_v_and_disable():
    start = params.load("default")
    safety = Safety(x_max=0.05, guard=0.99)  # a 4.5 V step runs past 5 cm before the guard can end it
    s = run_lockstep(_hidden_rig(), start, safety, segments=plan(start, safety, amplitudes=(4.5,))[2:3])
    assert "soft limit" in s.experiments.reason
    assert not s.rig.driver.enabled and s.rig.driver.output() == 0.0
    after = s.record.t_cmd >= s.experiments.log[-1][0] - 1e-4  # the record's clock is the encoder's
    assert after.any() and not s.record.enable[after].any() and (s.record.voltage[after] == 0).all()


def test_ctrl_c_mid_experiment_is_a_safe_stop():
    start = params.load("default")
    calls = []

    def stop_after_3_s() -> bool:
        calls.append(1)
        return len(calls) > 3000

    s = run_lockstep(_hidden_rig(), start, Safety.from_params(start), should_stop=stop_after_3_s)
    assert s.experiments.reason == "interrupted" and 2.9 < s.rig_seconds < 3.2
    assert not s.rig.driver.enabled and s.rig.driver.output() == 0.0


def test_no_encoder_data_stops_the_experiments_on_a_bus():
    start = params.load("default")
    s = run_on_bus(start, Safety.from_params(start), BusOptions.virtual(f"ident-{uuid.uuid4().hex}"))
    assert "encoder data older" in s.experiments.reason
    assert s.rig_seconds < 2.0
    assert s.record.t_cmd.size == 0 or not s.record.enable.any()


def test_a_trace_of_a_short_run_is_refused(tmp_path, online, files):
    short = tmp_path / "short.log"
    with can.LogReader(str(files / "ident.log")) as reader, can.Logger(str(short)) as logger:
        for k, m in enumerate(reader):
            if k > 500:
                break
            logger.on_message_received(m)
    with pytest.raises(Exception, match="encoder samples"):
        read_traces([short])


@pytest.mark.parametrize(
    ("argv", "message"),
    [
        (["identify", "-o", "x.toml"], "exactly one source"),
        (["identify", "--sim-params", "default", "--from", "a.log", "-o", "x.toml"], "exactly one source"),
        (["identify", "--from", "no-such-file.log", "-o", "{d}/x.toml"], "no such file"),
        (["identify", "--from", "{d}/garbage.log", "-o", "{d}/x.toml"], "not a readable CAN trace"),
        (["identify", "--from", "{d}/short.log", "-o", "{d}/x.toml"], "encoder samples"),
        (["identify", "--sim-params", "default", "-o", "{d}/x.txt"], "unknown file type"),
        (["identify", "--sim-params", "nope", "-o", "{d}/x.toml"], "neither a preset"),
        (["identify", "--sim-params", "default"], "nothing to write"),
    ],
)
def test_bad_input_exits_2_with_one_clear_line(argv, message, tmp_path, capsys):
    (tmp_path / "garbage.log").write_text("this is not a candump log\n(12.5) can0 12#zz\n")
    with can.Logger(str(tmp_path / "short.log")) as logger:
        logger.on_message_received(can.Message(timestamp=1.0, arbitration_id=0x110, data=bytes(8)))
    code = main([a.replace("{d}", str(tmp_path)) for a in argv])
    err = capsys.readouterr().err
    assert code == 2 and message in err and "Traceback" not in err
    assert len(err.strip().splitlines()) == 1


def test_the_plan_is_within_the_voltage_limit_and_covers_both_directions():
    start = params.load("default")
    safety = Safety.from_params(start, v_max=3.0)
    segs = plan(start, safety)
    names = [s.name for s in segs]
    assert {"ramp+", "ramp-", "prbs", "swing"} <= set(names)
    assert any(n.startswith("step+") for n in names) and any(n.startswith("step-") for n in names)
    for seg in segs:
        for k in range(200):
            t = seg.duration * k / 200
            assert abs(seg.program(t, 0.0, 0.0)) <= 3.0 + 1e-9 or seg.name == "prbs"
    assert all(s.duration > 0 for s in segs) and sum(s.duration for s in segs) + 0.5 < safety.t_max


@pytest.mark.realtime
def test_the_experiments_run_against_a_rig_on_a_bus_in_real_time():
    """The bus path against the simulated rig in a thread (``firmware-sim`` does the same in its own
    process: docs/identify.md): the short programme completes, the rig ends disabled at 0 V."""
    import threading

    from firmware_sim.rig import Rig, run_realtime
    from hil.timing import RealClock
    from hil.transport import FrameIO, open_bus

    ch = f"ident-rt-{uuid.uuid4().hex}"
    clock = RealClock()
    io = FrameIO(open_bus(BusOptions.virtual(ch)), time_source=clock.now)
    rig = Rig(_hidden_rig(), io, theta0=math.pi, t0=clock.now())
    done = threading.Event()
    th = threading.Thread(target=run_realtime, args=(rig, clock), kwargs={"should_stop": done.is_set}, daemon=True)
    th.start()
    start = params.load("default")
    safety = Safety.from_params(start, stale=0.3)  # this VM freezes for 100+ ms at times
    try:
        s = run_on_bus(start, safety, BusOptions.virtual(ch), rate=500.0,
                       segments=plan(start, safety, amplitudes=(3.0,), decay=3.0)[2:])
        time.sleep(0.1)
    finally:
        done.set()
        th.join(2)
        io.shutdown()
    assert s.experiments.reason == "complete", s.experiments.reason
    assert s.experiments.max_abs_x <= safety.x_max
    assert not rig.driver.enabled and rig.driver.output() == 0.0


def test_the_identify_sweep_kind_gives_a_recovery_row_for_a_hidden_rig():
    """One draw of tools/sweeps/identify-recovery.toml: identified through the frames, compared with the
    truth, and the identified design balances the true rig as the true design does."""
    from hil.suites.identify_recovery import markdown, summarize
    from hil.sweep.execute import columns_of, run_one
    from hil.sweep.spec import RunSpec

    spec = RunSpec(index=0, kind="identify", theta0=0.2, duration=4.0,
                   rig_set=("cartpole.M=1.3", "cartpole.m=0.12", "cartpole.l=0.28", "drive.R=3.2",
                            "cartpole.coulomb=0.6"), options=(("measured", "cartpole.m,cartpole.l"),))
    row = run_one(spec)
    assert row["error"] is None and row["experiments_ended"] == "complete"
    assert set(columns_of("identify", ())) - {"error", "wall_s"} <= set(row)
    for key in ("M_total", "force_per_volt", "b_total", "L_eq", "R", "M", "J"):
        assert abs(row[f"err_{key}_pct"]) < 3.0, (key, row[f"err_{key}_pct"])
    assert abs(row["coulomb_err_n"]) < 0.05 and row["within_tolerance"] is True
    assert row["rig_s"] <= 60.0 and row["fit_wall_s"] > 0
    assert row["balanced_identified"] and row["balanced_true"] and abs(row["settle_ratio"] - 1) < 0.1
    summary = summarize([row])
    assert summary["params"]["M_total"]["within"] == 1 and summary["as_good_as_true"] == 1
    assert "| M_total | 1/1" in markdown(summary)
    from hil.sweep import report  # hil sweep's summary carries the recovery table for these rows

    assert "recovery: 1 of 1 rigs identified" in report.markdown(report.summarize([row], ()))


def test_an_identify_run_with_an_unknown_option_is_a_failed_row():
    from hil.sweep.execute import run_one
    from hil.sweep.spec import RunSpec

    row = run_one(RunSpec(index=0, kind="identify", options=(("nope", 1.0),)))
    assert "unknown option 'nope'" in row["error"]
    row = run_one(RunSpec(index=0, kind="identify", options=(("decay", 100.0),)))
    assert "option decay: expected 3..60 s" in row["error"]


def test_the_identify_kinds_decay_option_sets_the_free_decay():
    """``decay`` reaches the experiments: the rig time grows by what the decay does (the 8 s decay of the
    first recovery study: rerun with options = { ..., decay = 8.0 })."""
    from hil.sweep.execute import run_one
    from hil.sweep.spec import RunSpec

    rows = [run_one(RunSpec(index=0, kind="identify", theta0=0.2, duration=1.0,
                            options=(("measured", "cartpole.m,cartpole.l"), ("decay", d)))) for d in (8.0, 20.0)]
    assert all(r["error"] is None and r["experiments_ended"] == "complete" for r in rows)
    assert rows[1]["rig_s"] - rows[0]["rig_s"] == pytest.approx(12.0, abs=0.1)


def test_the_intervals_widen_by_the_residuals_correlation():
    """White residuals keep the Gauss-Newton interval; an AR(1) with rho = 0.8 widens it by
    sqrt((1 + rho) / (1 - rho)) = 3, the integrated autocorrelation's square root."""
    import numpy as np

    from hil.ident.fit import _inflation

    rng = np.random.default_rng(1)
    assert 0.9 < _inflation(rng.normal(size=20000), [10000, 10000]) < 1.2
    e = rng.normal(size=20000)
    ar = np.empty_like(e)
    ar[0] = e[0]
    for i in range(1, e.size):
        ar[i] = 0.8 * ar[i - 1] + e[i]
    assert 2.6 < _inflation(ar, [e.size]) < 3.4


def test_a_stop_signal_during_the_fit_ends_it_without_a_result(online, files):
    from hil.ident.fit import FitInterruptedError, identify

    rec = read_traces([files / "ident.log"])
    with pytest.raises(FitInterruptedError):
        identify(rec, params.load(str(files / "start.toml")), should_stop=lambda: True)


def test_a_stop_signal_during_an_offline_fit_exits_0_and_writes_nothing(online, files, tmp_path, monkeypatch,
                                                                        capsys):
    import hil.cli.identify as cli

    def signalled() -> list[str]:  # what install_stop_signals returns once SIGTERM has arrived
        return ["SIGTERM"]

    monkeypatch.setattr(cli, "install_stop_signals", signalled)
    out = tmp_path / "rig.toml"
    code = main(["identify", "--from", str(files / "ident.log"), "--params", str(files / "start.toml"), "-o", str(out)])
    err = capsys.readouterr().err
    assert code == 0 and "interrupted by SIGTERM during the fit" in err and "Traceback" not in err
    assert not out.exists()
