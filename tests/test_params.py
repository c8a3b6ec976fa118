"""Parameter sets: presets, derived drive figures, TOML loading and its errors."""

from __future__ import annotations

import math

import pytest

from hil import params
from hil.errors import ParamsError


def test_presets_carry_the_seed_figures():
    s1 = params.load("seed-001").cartpole
    assert (s1.M, s1.m, s1.b, s1.l, s1.J, s1.g) == (1.42, 0.12, 0.1, 0.188, 0.0014, 9.8)
    s0 = params.load("seed-000").cartpole
    assert (s0.M, s0.m, s0.l, s0.g, s0.b) == (2.0, 1.0, 0.5, 10.0, 0.0)
    assert pytest.approx(1.0 * 1.0**2 / 12) == s0.J  # uniform rod of length 2l = 1 m about its centre


def test_drive_figures_follow_from_the_motor_constants():
    d = params.Drive()
    # facts.md: 1.72 N/V, back-EMF damping 7.72 N s/m, reflected rotor mass 0.133 kg
    assert d.force_per_volt == pytest.approx(1.72, abs=0.01)
    assert d.back_emf_damping == pytest.approx(7.72, abs=0.01)
    assert d.reflected_mass == pytest.approx(0.133, abs=0.001)


def test_toml_file_overrides_a_base_preset(tmp_path):
    f = tmp_path / "rig.toml"
    f.write_text('base = "seed-001"\nname = "lab3"\n[cartpole]\nb = 0.25\n[control]\nq = [100, 0, 5, 0]\n')
    p = params.load(f)
    assert p.name == "lab3"
    assert p.cartpole.b == 0.25 and p.cartpole.M == 1.42
    assert p.control.q == (100.0, 0.0, 5.0, 0.0)


@pytest.mark.parametrize(
    ("text", "names"),
    [
        ("[cartpole]\nM = -1\n", "cartpole.M"),
        ("[cartpole]\nmass = 1\n", "cartpole.mass"),
        ("[motor]\nR = 1\n", "[motor]"),
        ('[cartpole]\nM = "heavy"\n', "cartpole.M"),
        ("[limits]\nx_max = 0.5\n", "limits.x_max"),
        ("[control]\nq = [1, 2]\n", "control.q"),
        ('[control]\ninput = "torque"\n', "control.input"),
        ("[encoders]\ncart_sign = 2\n", "encoders.cart_sign"),
        ("cartpole = 3\n", "[cartpole]"),
        ("[cartpole\n", "not valid TOML"),
    ],
)
def test_bad_files_give_an_error_naming_the_key(tmp_path, text, names):
    f = tmp_path / "bad.toml"
    f.write_text(text)
    with pytest.raises(ParamsError, match=names.replace("[", r"\[").replace("]", r"\]").replace(".", r"\.")):
        params.load(f)


def test_unknown_preset_or_missing_file_is_a_clear_error():
    with pytest.raises(ParamsError, match="neither a preset"):
        params.load("no-such-rig")


def test_overrides_take_toml_values_and_check_them():
    p = params.override(params.load("seed-001"), ["cartpole.b=0", "control.input=force"])
    assert p.cartpole.b == 0.0 and p.control.input == "force"
    with pytest.raises(ParamsError, match=r"cartpole\.M"):
        params.override(p, ["cartpole.M=0"])
    with pytest.raises(ParamsError, match=r"section\.key=value"):
        params.override(p, ["b=1"])


def test_non_finite_values_are_refused(tmp_path):
    f = tmp_path / "nan.toml"
    f.write_text("[cartpole]\nM = nan\n")
    with pytest.raises(ParamsError, match="finite"):
        params.load(f)
    assert math.isfinite(params.load("default").cartpole.M)


def test_friction_and_current_limit_default_to_the_ideal_rig():
    p = params.load("default")
    assert (p.cartpole.coulomb, p.cartpole.stiction, p.cartpole.pivot_damping, p.cartpole.pivot_coulomb) == (0, 0, 0, 0)
    assert p.driver.current_limit == 0.0


def test_friction_keys_are_settable_by_toml_and_set(tmp_path):
    f = tmp_path / "rig.toml"
    f.write_text("[cartpole]\ncoulomb = 0.8\nstiction = 1.2\npivot_damping = 0.0024\n[driver]\ncurrent_limit = 4\n")
    p = params.override(params.load(f), ["cartpole.pivot_coulomb=1e-3"])
    assert (p.cartpole.coulomb, p.cartpole.stiction, p.cartpole.breakaway) == (0.8, 1.2, 1.2)
    assert p.cartpole.pivot_damping == 0.0024 and p.cartpole.pivot_coulomb == 1e-3
    assert p.driver.current_limit == 4.0


def test_stiction_zero_means_breakaway_at_the_coulomb_force():
    p = params.override(params.load("default"), ["cartpole.coulomb=0.5"])
    assert p.cartpole.stiction == 0.0 and p.cartpole.breakaway == 0.5


@pytest.mark.parametrize(
    "key", ["cartpole.coulomb", "cartpole.stiction", "cartpole.pivot_damping", "cartpole.pivot_coulomb",
            "driver.current_limit"],
)
def test_negative_friction_or_current_limit_is_an_error_naming_the_key(key):
    with pytest.raises(ParamsError, match=key.replace(".", r"\.")):
        params.override(params.load("default"), [f"{key}=-0.1"])


def test_stiction_below_coulomb_is_an_error_naming_stiction():
    with pytest.raises(ParamsError, match=r"cartpole\.stiction .* must be >= cartpole\.coulomb"):
        params.override(params.load("default"), ["cartpole.coulomb=1.0", "cartpole.stiction=0.5"])


def test_timing_figures_default_to_a_1_mbit_bus_100_us_compute_and_a_20_khz_pwm():
    p = params.load("default")
    assert p.bus.bitrate == 1e6 and p.bus.load == 0.0
    assert p.control.compute_latency == 100e-6 and p.driver.update_period == 50e-6
    p2 = params.override(p, ["bus.bitrate=500e3", "bus.load=0.5", "bus.load_id=0x700", "control.compute_latency=0"])
    assert (p2.bus.bitrate, p2.bus.load, p2.bus.load_id, p2.control.compute_latency) == (500e3, 0.5, 0x700, 0.0)


@pytest.mark.parametrize("item, key", [
    ("bus.bitrate=0", "bus.bitrate"), ("bus.load=1", "bus.load"), ("bus.load=-0.1", "bus.load"),
    ("bus.load_id=2048", "bus.load_id"), ("control.compute_latency=-1e-6", "control.compute_latency"),
    ("driver.update_period=-1e-6", "driver.update_period"),
])
def test_bad_timing_figures_are_errors_naming_the_key(item, key):
    with pytest.raises(ParamsError, match=key.replace(".", r"\.")):
        params.override(params.load("default"), [item])


def test_the_quanser_ip02_preset_carries_quansers_published_figures():
    p = params.load("quanser-ip02")
    cp = p.cartpole
    assert (cp.M, cp.m, cp.l, cp.J, cp.b, cp.pivot_damping) == (0.57, 0.23, 0.3302, 7.88e-3, 4.3, 0.0024)
    # the long pendulum is nearly a uniform rod of twice the pivot-to-centre length, J = m (2 l)^2 / 12 (the
    # published figure is 6 % below that)
    rod = params.CartPole.uniform_rod_inertia(cp.m, cp.l)
    assert abs(cp.J - rod) < 0.1 * rod
    assert p.drive.force_per_volt == pytest.approx(1.72, abs=0.01)  # Quanser's F = 1.72 N/V at stall
    assert p.drive.back_emf_damping == pytest.approx(7.72, abs=0.02)
    assert p.track.length == 0.814 and p.encoders.cart_m_per_count == 22.75e-6
    assert p.encoders.pend_rad_per_count == pytest.approx(2 * math.pi / 4096)
    assert p.driver.current_limit == 4.0 and p.driver.v_limit == 10.0
    assert p.limits.x_max == 0.30 and p.limits.theta_max == pytest.approx(math.radians(20))
    # the estimated dry friction: a break-away force of a fraction of a volt's worth, kinetic friction below it
    assert 0 < cp.coulomb < cp.stiction < 0.5 * p.drive.force_per_volt


def test_the_quanser_ip02_preset_designs_a_stable_loop_that_balances_its_frictionless_rig():
    from hil.app.sim import SimConfig, run_sim
    from hil.control.design import make_design

    p = params.load("quanser-ip02")
    d = make_design(p)
    assert max(abs(z) for z in d.poles_d) < 1.0
    # with the estimated dry friction today's controller takes the held cart for a stuck encoder (issue 9's
    # controller side); without it the loop catches and holds
    rig = params.rig_override(p, ["cartpole.coulomb=0", "cartpole.stiction=0"])
    s = run_sim(p, d, SimConfig(duration=4.0, rig_params=rig)).summary
    assert s["balanced"], s["reason"]
    assert s["max_abs_x_m"] < p.limits.x_max


@pytest.mark.parametrize("value", [2**53 + 1, 10**400])
def test_an_integer_a_float_cannot_hold_is_an_error_not_a_rounded_value(value):
    """Hypothesis found bus.bitrate = 2**53 + 1 stored as 2**53; 10**400 overflowed float()."""
    with pytest.raises(params.ParamsError, match=r"bus\.bitrate"):
        params.override(params.load("default"), [f"bus.bitrate={value}"])
