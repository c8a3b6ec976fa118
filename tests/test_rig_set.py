"""Mismatch is one flag: ``--rig-set`` changes the simulated rig alone, the design keeps its parameters."""

from __future__ import annotations

import json
import subprocess
import sys

import pytest

from hil import params
from hil.app.sim import SimConfig, run_sim
from hil.errors import ParamsError
from hil.suites.robustness import AXES, Runs, scaled_rig
from hil.sweep.backends import Serial
from tests.conftest import cached_design

P = params.preset("default")


def test_a_rig_override_changes_the_rig_and_lists_each_difference():
    rig = params.rig_override(P, ["cartpole.coulomb=0.5", "cartpole.stiction=0.65", "bus.bitrate=500e3"])
    assert rig.cartpole.coulomb == 0.5 and rig.bus.bitrate == 500e3
    assert P.cartpole.coulomb == 0.0  # the design's parameters are untouched
    assert params.differences(P, rig) == [
        {"key": "cartpole.coulomb", "design": 0.0, "rig": 0.5},
        {"key": "cartpole.stiction", "design": 0.0, "rig": 0.65},
        {"key": "bus.bitrate", "design": 1e6, "rig": 500e3},
    ]
    assert params.rig_override(P, []) is P and params.differences(P, P) == []


@pytest.mark.parametrize("item", ["control.q=[1,0,1,0]", "limits.catch_angle=0.1", "estimator.force_noise=1"])
def test_a_rig_override_of_what_only_the_controller_reads_is_refused(item):
    with pytest.raises(ParamsError, match="does not use"):
        params.rig_override(P, [item])


@pytest.mark.parametrize("item", ["cartpole.nope=1", "cartpole.M=-1", "bus.load=1.5", "bus.load_id=4096"])
def test_a_bad_rig_override_names_its_key(item):
    with pytest.raises(ParamsError, match=item.split("=")[0].split(".")[1]):
        params.rig_override(P, [item])


def test_the_rig_runs_its_own_parameters_while_the_controller_keeps_the_design():
    rig = params.rig_override(P, ["cartpole.m=0.13", "driver.v_limit=6"])
    res = run_sim(P, cached_design("default"), SimConfig(duration=1.0, rig_params=rig))
    assert res.rig.p.cartpole.m == 0.13 and res.rig.driver.params.v_limit == 6.0
    assert res.node.ctl.sup.v_limit == P.driver.v_limit  # the controller still believes the design's 10 V
    keys = [d["key"] for d in res.summary["rig_differences"]]
    assert keys == ["cartpole.m", "driver.v_limit"]
    assert res.summary["max_abs_voltage_v"] > 0


def test_the_robustness_sweep_uses_the_same_mechanism():
    assert scaled_rig(P, "m", 1.2).cartpole.m == pytest.approx(P.cartpole.m * 1.2)
    assert [d["key"] for d in params.differences(P, scaled_rig(P, "l", 0.8))] == ["cartpole.l", "cartpole.J"]
    runs = Runs("default", (), P, Serial(), duration=1.0, rig_set=("cartpole.coulomb=0.1",))
    assert runs.spec(AXES[0], 0.1).rig_set == ("cartpole.coulomb=0.1",)
    (out,) = runs.batch([("rig-set", AXES[0], 0.1)])
    assert out["final_mode"] in ("balancing", "stopped", "fault")  # it ran, under the design it was given
    assert len(runs.runs) == 1


def hil_sim(*args: str) -> subprocess.CompletedProcess:
    return subprocess.run(
        [sys.executable, "-m", "hil.cli.main", "sim", "--lockstep", *args], capture_output=True, text=True, timeout=300
    )


def test_hil_sim_rig_set_reports_the_differences_in_json_and_text():
    res = hil_sim("--duration", "0.5", "--json", "--rig-set", "cartpole.coulomb=0.2", "--bus-load", "0.3")
    assert res.returncode in (0, 1), res.stderr
    s = json.loads(res.stdout)
    assert {"key": "cartpole.coulomb", "design": 0.0, "rig": 0.2} in s["rig_differences"]
    assert {"key": "bus.load", "design": 0.0, "rig": 0.3} in s["rig_differences"]
    assert s["timing_model"]["foreign_load"] == 0.3
    text = hil_sim("--duration", "0.5", "--rig-set", "cartpole.coulomb=0.2")
    assert "rig differs" in text.stdout and "cartpole.coulomb: design 0.0, rig 0.2" in text.stdout


@pytest.mark.parametrize("args", [("--rig-set", "control.r=1"), ("--rig-set", "cartpole"), ("--bus-load", "1.2")])
def test_hil_sim_bad_rig_set_is_one_line_and_exit_2(args):
    res = hil_sim("--duration", "0.1", *args)
    assert res.returncode == 2
    assert "Traceback" not in res.stderr, res.stderr
    assert len([line for line in res.stderr.splitlines() if "error:" in line]) == 1, res.stderr
