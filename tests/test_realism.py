"""The realism table (issue 9): its rows are the issue's effects and levels, each a ``realism`` run on the sweep
engine; the armature current it reports is the plant's; a short run of a row gives what the table says of it.

Figures (30 s and 60 s runs) come from ``python3 -m hil.suites.realism --json``; these runs are short.
"""

from __future__ import annotations

import math
import subprocess
import sys

import numpy as np
import pytest

from firmware_sim.plant import Plant
from hil import params
from hil.suites.realism import ROWS, STICTION_RATIO, TARGETS, armature_current, specs_of
from hil.sweep.backends import Pool, Serial
from hil.sweep.engine import map_rows
from hil.sweep.execute import run_one


def row_named(start: str):
    return next(r for r in ROWS if r.label.startswith(start))


def overrides(r) -> dict[str, float]:
    return {k: float(v) for k, v in (a.split("=", 1) for a in r.set_)}


# -- the rows are the issue's ------------------------------------------------------------------------------
def test_the_cart_friction_rows_are_the_issues_levels_with_stiction_1_3_times_coulomb():
    levels = [overrides(r) for r in ROWS if r.group == "cart dry friction"]
    assert [lv["cartpole.coulomb"] for lv in levels] == [0.0, 0.1, 0.5, 1.0, 2.0]
    for lv in levels:
        assert lv["cartpole.stiction"] == pytest.approx(STICTION_RATIO * lv["cartpole.coulomb"])


def test_the_amplifier_bus_and_all_effects_rows_are_there():
    assert [overrides(r)["driver.current_limit"] for r in ROWS if r.group == "amplifier"] == [4.0, 3.0, 2.0]
    bus = [(overrides(r)["bus.bitrate"], overrides(r).get("bus.load", 0.0)) for r in ROWS if r.group == "bus timing"]
    assert {(1e6, 0.0), (5e5, 0.5), (5e5, 0.3)} <= set(bus)
    assert any(r.params == "quanser-ip02" for r in ROWS if r.group == "all effects")
    for spec in specs_of(ROWS + TARGETS):
        p = params.load(spec.params, spec.set_)
        params.rig_override(p, spec.rig_set)  # every row's parameters load
        assert spec.kind == "realism" and spec.theta0 == 0.2


def test_the_targets_are_the_issues_rigs_for_60_s():
    for t, f, pp in zip(TARGETS, (0.5, 1.0), (0.010, 0.020)):
        lv = overrides(t)
        assert lv["cartpole.coulomb"] == f and lv["cartpole.stiction"] == pytest.approx(1.3 * f)
        assert lv["driver.current_limit"] == 4.0 and lv["bus.bitrate"] == 1e6 and lv["cartpole.pivot_damping"] > 0
        assert t.duration == 60.0 and t.target_pp_m == pp


# -- the armature current ----------------------------------------------------------------------------------
@pytest.mark.parametrize("limit", [0.0, 2.0])
def test_the_reported_current_is_the_plants_integrated_current_at_each_cycle_end(limit: float):
    """Commands that change every millisecond, applied 250 us after the deadline (as the timed bus does)."""
    p = params.override(params.load("default"), [f"driver.current_limit={limit!r}"])
    plant = Plant(p, theta0=0.0)
    rng = np.random.default_rng(3)
    v_old, applied, x_dot, current = 0.0, [], [], []
    for _ in range(300):
        v_new = float(rng.uniform(-10.0, 10.0))
        plant.advance(250e-6, v_old)
        plant.advance(750e-6, v_new)
        v_old = v_new
        applied.append(v_new)
        x_dot.append(plant.s.x_dot)
        current.append(plant.s.current)
    got = armature_current(p, np.asarray(applied), np.asarray(x_dot))
    assert np.max(np.abs(got - np.asarray(current))) < 0.01  # A, against currents of amperes
    assert np.max(np.abs(current)) > 1.0
    if limit:
        assert np.max(np.abs(got)) <= limit


# -- runs of the table's rows -------------------------------------------------------------------------------
def test_a_short_run_of_the_friction_and_current_limit_rows_balances_within_the_limit():
    picked = [row_named("Coulomb 0.5 N"), row_named("current limit 2 A")]
    friction, limited = (run_one(s) for s in specs_of(picked, duration=4.0))
    for r in (friction, limited):
        assert r["error"] is None and r["balanced"] and r["fault_count"] == 0
        assert r["max_abs_theta_after_rad"] < math.radians(0.5)
    assert limited["current_limit_a"] == 2.0
    assert 1.5 < limited["max_abs_current_a"] <= 2.0 + 1e-9  # the catch needs the whole 2 A
    assert friction["max_abs_current_a"] <= 10.0 / 2.6 * 1.2  # about the stall current at 10 V


def test_a_design_told_the_rig_is_frictionless_balances_a_cart_held_by_friction_without_a_false_fault():
    r = run_one(specs_of([row_named("design frictionless")], duration=10.0)[0])
    assert r["error"] is None and r["balanced"] and r["fault_count"] == 0


def test_a_design_that_under_estimates_the_friction_twice_over_still_balances():
    """The rig's 1.3 N stiction is inside limits.hold_force (1.5 N): the watch trusts friction to hold that."""
    r = run_one(specs_of([row_named("design 0.5 N, rig 1 N")], duration=10.0)[0])
    assert r["error"] is None and r["balanced"] and r["fault_count"] == 0


def test_a_rig_that_holds_the_cart_harder_than_the_watch_trusts_stops_on_the_hold_force():
    """2.6 N of stiction against a design told 0.5 N: pushed past 1.5 N with no count is a frozen encoder to
    the watch (it cannot tell the two apart; docs/rig.md says what to set)."""
    r = run_one(specs_of([row_named("design 0.5 N, rig 2 N")], duration=10.0)[0])
    assert r["error"] is None and not r["balanced"] and "hold" in r["first_fault"]


def test_the_realism_rows_are_the_same_serially_and_on_two_workers():
    specs = specs_of([row_named("500 kbit/s, 30 %"), row_named("pivot")], duration=2.0)
    strip = lambda rows: [{k: v for k, v in r.items() if k != "wall_s"} for r in rows]  # noqa: E731
    serial = strip(map_rows(Serial(), specs))
    pool = Pool(2)
    try:
        parallel = strip(map_rows(pool, specs))
    finally:
        pool.close()
    assert serial == parallel and all(r["error"] is None for r in serial)
    assert serial[0]["delay_p50_us"] > serial[1]["delay_p50_us"]  # a slower, loaded bus delays the command


@pytest.mark.parametrize("argv, says", [(["--workers", "0"], "--workers"), (["--duration", "-1"], "--duration"),
                                       (["--bogus"], "--bogus")])
def test_bad_input_exits_2_with_one_error_line(argv: list[str], says: str):
    out = subprocess.run([sys.executable, "-m", "hil.suites.realism", *argv], capture_output=True, text=True,
                         timeout=120)
    assert out.returncode == 2 and "Traceback" not in out.stderr
    errors = [line for line in out.stderr.splitlines() if "error:" in line]
    assert len(errors) == 1 and says in errors[0]
