"""The command lines: exit codes 0/1/2, JSON outputs, clear errors instead of tracebacks."""

from __future__ import annotations

import json
import subprocess
import sys

import pytest

from hil.cli.main import main as hil_main


def run_hil(*args: str) -> subprocess.CompletedProcess:
    return subprocess.run([sys.executable, "-m", "hil.cli.main", *args], capture_output=True, text=True, timeout=120)


def test_design_json_reproduces_the_seed_matrices(capsys):
    assert hil_main(["design", "--params", "seed-001", "--input", "force", "--set", "cartpole.b=0", "--json"]) == 0
    rep = json.loads(capsys.readouterr().out)
    assert rep["states"] == ["theta", "theta_dot", "x", "x_dot"]
    assert rep["A"][1][0] == pytest.approx(41.63, abs=0.01) and rep["B"][1][0] == pytest.approx(-2.7584, abs=1e-4)
    assert rep["K_continuous"][2] == pytest.approx(-10.0)
    assert {"Ad", "Bd", "K_discrete", "kalman_gain", "poles_continuous", "poles_discrete"} <= rep.keys()


def test_design_text_report(capsys):
    assert hil_main(["design", "--params", "default", "--rate", "200", "--q", "100,0,10,0", "--r", "0.5"]) == 0
    out = capsys.readouterr().out
    assert "200 Hz" in out and "K (discrete dlqr)" in out and "Q = diag(100, 0, 10, 0), R = 0.5" in out


def test_sim_json_summary_and_exit_code_0_when_balanced(tmp_path, capsys):
    trace, tel, png = tmp_path / "t.log", tmp_path / "t.csv", tmp_path / "t.png"
    code = hil_main(["sim", "--lockstep", "--duration", "2", "--json", "--trace", str(trace), "--telemetry", str(tel),
                     "--plot", str(png)])
    s = json.loads(capsys.readouterr().out)
    assert code == 0 and s["balanced"] is True
    for key in ("settle_time_s", "max_abs_theta_rad", "max_abs_x_m", "final_theta_rad", "final_x_m",
                "max_abs_voltage_v", "cycles", "deadline_misses", "frames", "compute_us", "sim_seconds",
                "wall_seconds"):
        assert key in s
    assert png.stat().st_size > 10_000
    assert len(tel.read_text().splitlines()) == 2001
    import can

    frames = list(can.LogReader(str(trace)))
    ids = {m.arbitration_id for m in frames}
    assert {0x101, 0x110, 0x120} <= ids and len(frames) > 4000
    assert hil_main(["plot", str(tel), "-o", str(tmp_path / "again.png")]) == 0


def test_sim_exit_code_1_when_not_balanced(capsys):
    assert hil_main(["sim", "--lockstep", "--duration", "1", "--theta0", "0.25", "--set", "driver.v_limit=0.3"]) == 1


@pytest.mark.parametrize(
    ("args", "message"),
    [
        (["sim", "--params", "nope"], "neither a preset"),
        (["sim", "--set", "cartpole.M=-1"], "cartpole.M"),
        (["design", "--q", "1,2,3"], "expected 4"),
        (["sim", "--duration", "-1"], "argument --duration"),
        (["run", "-i", "socketcan", "-c", "no-such-can9", "--ignore-config", "--duration", "1"], "cannot open CAN bus"),
        (["run", "--ignore-config", "--duration", "1"], "no --interface"),
        (["frobnicate"], "invalid choice"),
    ],
)
def test_usage_and_configuration_errors_exit_2_without_a_traceback(args, message):
    res = run_hil(*args)
    assert res.returncode == 2, res.stderr
    assert message in res.stderr and "Traceback" not in res.stderr


def test_bad_toml_file_exits_2_naming_the_key(tmp_path):
    f = tmp_path / "rig.toml"
    f.write_text("[drive]\nRR = 2\n")
    res = run_hil("design", "--params", str(f))
    assert res.returncode == 2 and "drive.RR" in res.stderr and "Traceback" not in res.stderr


def test_firmware_sim_bad_bus_and_bad_params_exit_2():
    for args, msg in ((["-i", "socketcan", "-c", "no-such-can9", "--ignore-config"], "cannot open CAN bus"),
                      (["-i", "virtual", "-c", "x", "--params", "nope"], "neither a preset"),
                      (["-i", "virtual", "-c", "x", "--x0", "2"], "end stops")):
        res = subprocess.run([sys.executable, "-m", "firmware_sim.cli", *args], capture_output=True, text=True,
                             timeout=60)
        assert res.returncode == 2 and msg in res.stderr and "Traceback" not in res.stderr


def test_run_takes_a_frozen_design_and_refuses_one_for_another_rate(tmp_path):
    f = tmp_path / "d.json"
    f.write_text(run_hil("design", "--json").stdout)
    res = run_hil("run", "--design", str(f), "--rate", "500", "-i", "virtual", "-c", "x", "--ignore-config")
    assert res.returncode == 2 and "is for 1000 Hz" in res.stderr
    f.write_text("{not json")
    res = run_hil("run", "--design", str(f), "-i", "virtual", "-c", "x", "--ignore-config")
    assert res.returncode == 2 and "cannot read design" in res.stderr and "Traceback" not in res.stderr
